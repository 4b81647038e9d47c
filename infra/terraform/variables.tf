# Inputs of infra/terraform (see main.tf). NOT APPLIED HERE: no AWS account on the machine this
# was written on.

variable "region" {
  description = "AWS region of the bucket and the queue."
  type        = string
  default     = "eu-central-1"
}

variable "bucket_name" {
  description = "Evidence bucket (globally unique). Object Lock can only be enabled at creation."
  type        = string
}

variable "evidence_retention_days" {
  description = "COMPLIANCE retention the ingest service puts on every evidence object; must equal retention_days in the eds-cloud [store] config. Writes to evidence prefixes without COMPLIANCE mode are denied."
  type        = number
  default     = 3650

  validation {
    condition     = var.evidence_retention_days >= 1 && floor(var.evidence_retention_days) == var.evidence_retention_days
    error_message = "evidence_retention_days must be a whole number of days, at least 1."
  }
}

variable "default_retention_days" {
  description = "Bucket default COMPLIANCE retention, for objects written without Object Lock headers. It also locks the working-state objects (uploads/, outbox/, delivered/), whose old versions stay until it expires, so it is kept short: evidence carries its own, longer retention."
  type        = number
  default     = 1

  validation {
    condition     = var.default_retention_days >= 1 && floor(var.default_retention_days) == var.default_retention_days
    error_message = "default_retention_days must be a whole number of days, at least 1."
  }
}

variable "queue_name" {
  description = "Flag queue name; a FIFO queue, so it must end in .fifo."
  type        = string
  default     = "edgesentry-flags.fifo"

  validation {
    condition     = endswith(var.queue_name, ".fifo")
    error_message = "queue_name must end in .fifo (FIFO queue)."
  }
}

variable "ingest_role_name" {
  description = "Name of the IAM role the ingest service runs as."
  type        = string
  default     = "edgesentry-ingest"
}

variable "ingest_trusted_services" {
  description = "AWS service principals allowed to assume the ingest role (ECS tasks by default)."
  type        = list(string)
  default     = ["ecs-tasks.amazonaws.com"]
}

variable "tags" {
  description = "Tags on every resource."
  type        = map(string)
  default = {
    project = "edgesentry"
  }
}
