"""tfvs_cli.sim layer (see docs/architecture.md)."""
