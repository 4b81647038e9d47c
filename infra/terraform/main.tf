# EdgeSentry cloud resources on AWS: the WORM evidence bucket (S3 Object Lock, COMPLIANCE), the
# flag queue (SQS FIFO) and a least-privilege IAM role for the ingest service (eds-cloud).
#
# NOT APPLIED HERE: the machine this was written on has no AWS account or credentials, so this
# configuration has never been planned or applied against AWS. `terraform fmt -check` passes;
# `terraform validate` was not run (it needs the AWS provider from the Terraform registry, which
# that machine cannot reach).
#
#   terraform init && terraform apply -var bucket_name=<globally-unique-name>
#
# What the ingest role can do, and what it deliberately cannot:
#   s3:ListBucket, s3:GetObject              read and list everything in the bucket
#   s3:ListBucketVersions, s3:GetObjectVersion,
#   s3:GetObjectRetention                    read evidence by its first (locked) version and
#                                            notice versions added over it (tampering)
#   s3:GetBucketObjectLockConfiguration      eds-cloud checks Object Lock is Enabled at start
#   s3:PutObject                             only with If-None-Match (create-if-absent), and on
#                                            evidence prefixes only with Object Lock COMPLIANCE
#   s3:DeleteObject                          only on the state prefixes uploads/ outbox/ delivered/
#   sqs:SendMessage, sqs:GetQueueAttributes  the flag queue (checked to exist and be FIFO)
# Not granted: s3:PutObjectRetention (no shortening or extending a retention),
# s3:DeleteObjectVersion, s3:BypassGovernanceRetention, s3:PutBucketObjectLockConfiguration,
# s3:PutObjectLegalHold, s3:CreateBucket.

terraform {
  required_version = ">= 1.5"

  required_providers {
    aws = {
      source  = "hashicorp/aws"
      version = ">= 5.0, < 7.0"
    }
  }
}

provider "aws" {
  region = var.region

  default_tags {
    tags = var.tags
  }
}

locals {
  # Key layout: cloud/src/layout.rs.
  evidence_prefixes = ["records/", "equivocations/", "blobs/", "blobrefs/", "checkpoints/"]
  state_prefixes    = ["uploads/", "outbox/", "delivered/"]
}

# ---- evidence bucket ------------------------------------------------------------------------

resource "aws_s3_bucket" "evidence" {
  bucket              = var.bucket_name
  object_lock_enabled = true

  # Locked objects cannot be deleted anyway; this keeps terraform from trying.
  force_destroy = false

  lifecycle {
    prevent_destroy = true
  }
}

resource "aws_s3_bucket_versioning" "evidence" {
  bucket = aws_s3_bucket.evidence.id

  versioning_configuration {
    status = "Enabled"
  }
}

resource "aws_s3_bucket_object_lock_configuration" "evidence" {
  bucket = aws_s3_bucket.evidence.id

  rule {
    default_retention {
      mode = "COMPLIANCE"
      days = var.default_retention_days
    }
  }

  depends_on = [aws_s3_bucket_versioning.evidence]
}

resource "aws_s3_bucket_public_access_block" "evidence" {
  bucket = aws_s3_bucket.evidence.id

  block_public_acls       = true
  block_public_policy     = true
  ignore_public_acls      = true
  restrict_public_buckets = true
}

resource "aws_s3_bucket_ownership_controls" "evidence" {
  bucket = aws_s3_bucket.evidence.id

  rule {
    object_ownership = "BucketOwnerEnforced"
  }
}

resource "aws_s3_bucket_server_side_encryption_configuration" "evidence" {
  bucket = aws_s3_bucket.evidence.id

  rule {
    apply_server_side_encryption_by_default {
      sse_algorithm = "AES256"
    }
  }
}

# Working state is deleted by the service (a delete marker on this versioned bucket); its old
# versions go once the default retention has passed. Evidence has no lifecycle rule.
resource "aws_s3_bucket_lifecycle_configuration" "evidence" {
  bucket = aws_s3_bucket.evidence.id

  dynamic "rule" {
    for_each = toset(local.state_prefixes)

    content {
      id     = "expire-state-${trimsuffix(rule.value, "/")}"
      status = "Enabled"

      filter {
        prefix = rule.value
      }

      noncurrent_version_expiration {
        noncurrent_days = var.default_retention_days + 1
      }

      expiration {
        expired_object_delete_marker = true
      }
    }
  }

  depends_on = [aws_s3_bucket_versioning.evidence]
}

data "aws_iam_policy_document" "bucket" {
  statement {
    sid     = "DenyInsecureTransport"
    effect  = "Deny"
    actions = ["s3:*"]
    resources = [
      aws_s3_bucket.evidence.arn,
      "${aws_s3_bucket.evidence.arn}/*",
    ]

    principals {
      type        = "*"
      identifiers = ["*"]
    }

    condition {
      test     = "Bool"
      variable = "aws:SecureTransport"
      values   = ["false"]
    }
  }

  # For every principal, not only the ingest role: a PUT without If-None-Match would add a new
  # current version over locked evidence (Object Lock keeps the original, but a plain GET then
  # reads the forgery). eds-cloud sends If-None-Match: * on every write.
  statement {
    sid       = "DenyPutWithoutIfNoneMatch"
    effect    = "Deny"
    actions   = ["s3:PutObject"]
    resources = ["${aws_s3_bucket.evidence.arn}/*"]

    principals {
      type        = "*"
      identifiers = ["*"]
    }

    condition {
      test     = "Null"
      variable = "s3:if-none-match"
      values   = ["true"]
    }
  }
}

resource "aws_s3_bucket_policy" "evidence" {
  bucket = aws_s3_bucket.evidence.id
  policy = data.aws_iam_policy_document.bucket.json

  depends_on = [aws_s3_bucket_public_access_block.evidence]
}

# ---- flag queue -----------------------------------------------------------------------------

resource "aws_sqs_queue" "flags" {
  name       = var.queue_name
  fifo_queue = true

  # eds-cloud sends an explicit deduplication id (the record hash): content-based dedup off.
  content_based_deduplication = false
  deduplication_scope         = "queue"
  fifo_throughput_limit       = "perQueue"

  message_retention_seconds = 1209600 # 14 days, the maximum
  sqs_managed_sse_enabled   = true
}

# ---- ingest role ----------------------------------------------------------------------------

data "aws_iam_policy_document" "ingest_assume" {
  statement {
    actions = ["sts:AssumeRole"]

    principals {
      type        = "Service"
      identifiers = var.ingest_trusted_services
    }
  }
}

resource "aws_iam_role" "ingest" {
  name               = var.ingest_role_name
  assume_role_policy = data.aws_iam_policy_document.ingest_assume.json
}

data "aws_iam_policy_document" "ingest" {
  statement {
    sid       = "ListBucket"
    actions   = ["s3:ListBucket"]
    resources = [aws_s3_bucket.evidence.arn]
  }

  statement {
    sid       = "CheckObjectLock"
    actions   = ["s3:GetBucketObjectLockConfiguration"]
    resources = [aws_s3_bucket.evidence.arn]
  }

  statement {
    sid       = "ListVersions"
    actions   = ["s3:ListBucketVersions"]
    resources = [aws_s3_bucket.evidence.arn]
  }

  statement {
    sid       = "ReadObjects"
    actions   = ["s3:GetObject", "s3:GetObjectVersion", "s3:GetObjectRetention"]
    resources = ["${aws_s3_bucket.evidence.arn}/*"]
  }

  statement {
    sid       = "CreateObjects"
    actions   = ["s3:PutObject"]
    resources = ["${aws_s3_bucket.evidence.arn}/*"]
  }

  # Every write of the service carries If-None-Match: *; a write without it could add a
  # version over existing evidence.
  statement {
    sid       = "DenyUnconditionalPut"
    effect    = "Deny"
    actions   = ["s3:PutObject"]
    resources = ["${aws_s3_bucket.evidence.arn}/*"]

    condition {
      test     = "Null"
      variable = "s3:if-none-match"
      values   = ["true"]
    }
  }

  # Evidence must be written under COMPLIANCE (StringNotEquals also matches an absent header).
  statement {
    sid     = "DenyEvidenceWithoutCompliance"
    effect  = "Deny"
    actions = ["s3:PutObject"]
    resources = [
      for p in local.evidence_prefixes : "${aws_s3_bucket.evidence.arn}/${p}*"
    ]

    condition {
      test     = "StringNotEquals"
      variable = "s3:object-lock-mode"
      values   = ["COMPLIANCE"]
    }
  }

  statement {
    sid     = "DeleteStateOnly"
    actions = ["s3:DeleteObject"]
    resources = [
      for p in local.state_prefixes : "${aws_s3_bucket.evidence.arn}/${p}*"
    ]
  }

  statement {
    sid       = "SendFlags"
    actions   = ["sqs:SendMessage", "sqs:GetQueueAttributes"]
    resources = [aws_sqs_queue.flags.arn]
  }
}

resource "aws_iam_policy" "ingest" {
  name        = "${var.ingest_role_name}-policy"
  description = "EdgeSentry ingest: create-if-absent writes, COMPLIANCE evidence, state deletes only, flag sends."
  policy      = data.aws_iam_policy_document.ingest.json
}

resource "aws_iam_role_policy_attachment" "ingest" {
  role       = aws_iam_role.ingest.name
  policy_arn = aws_iam_policy.ingest.arn
}
