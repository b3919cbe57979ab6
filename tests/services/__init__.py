"""Real servers the tests start and stop: PostgreSQL, NATS (no mocks)."""
