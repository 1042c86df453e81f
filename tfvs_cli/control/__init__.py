"""tfvs_cli.control layer (see docs/architecture.md)."""
