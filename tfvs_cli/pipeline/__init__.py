"""What each command does: record, reference, servo, run logs, replay (see
docs/architecture.md)."""
