"""tfvs_cli.vision layer (see docs/architecture.md)."""
