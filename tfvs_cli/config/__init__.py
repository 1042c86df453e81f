"""What can I configure: frozen models of scenarios, studies, perturbations and controller
parameters (see docs/architecture.md)."""
