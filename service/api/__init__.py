"""The HTTP API (v1): thin routers per resource, schemas and dependencies."""
