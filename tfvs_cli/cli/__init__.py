"""tfvs_cli.cli layer (see docs/architecture.md)."""
