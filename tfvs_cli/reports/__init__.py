"""How results are summarised: statuses, metrics, tables, figures, the index (see
docs/architecture.md)."""
