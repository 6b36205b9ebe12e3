"""Tests of the service, :mod:`segxferd`: SQLite and Postgres, HTTP, worker processes."""
