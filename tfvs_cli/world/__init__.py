"""How a config becomes a simulated world: scenario geometry, sensors, plants, seeding
(see docs/architecture.md)."""
