# Outputs of infra/terraform, for the eds-cloud config ([store] bucket/region, [flags.sqs]
# queue_url) and the deployment (role). NOT APPLIED HERE: no AWS account on this machine.

output "bucket" {
  description = "Evidence bucket name ([store] bucket)."
  value       = aws_s3_bucket.evidence.id
}

output "bucket_arn" {
  description = "Evidence bucket ARN."
  value       = aws_s3_bucket.evidence.arn
}

output "region" {
  description = "Region ([store] region, [flags.sqs] region)."
  value       = var.region
}

output "queue_url" {
  description = "Flag queue URL ([flags.sqs] queue_url)."
  value       = aws_sqs_queue.flags.url
}

output "queue_arn" {
  description = "Flag queue ARN."
  value       = aws_sqs_queue.flags.arn
}

output "ingest_role_arn" {
  description = "IAM role the ingest service runs as."
  value       = aws_iam_role.ingest.arn
}

output "ingest_policy_arn" {
  description = "The ingest role's policy."
  value       = aws_iam_policy.ingest.arn
}
