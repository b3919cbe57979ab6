"""The clinic's server: records, accounts, audit, encrypted storage (see docs/clinic.md)."""
