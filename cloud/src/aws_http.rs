//! The HTTP client of the AWS SDK (the S3 store and the SQS flag sink): hyper 1 with rustls
//! on the `ring` provider, HTTP and HTTPS, the platform's root certificates. The SDK's default
//! client would add aws-lc-sys (a C library build) and, through other defaults, a second
//! hyper + rustls stack; `ring` is already in the workspace for ureq.

use aws_smithy_http_client::tls::{self, rustls_provider::CryptoMode};
use aws_smithy_http_client::Builder;

/// The client to hand to `aws_config::ConfigLoader::http_client`.
pub fn https_client() -> impl aws_sdk_s3::config::HttpClient + 'static {
    Builder::new()
        .tls_provider(tls::Provider::Rustls(CryptoMode::Ring))
        .build_https()
}
