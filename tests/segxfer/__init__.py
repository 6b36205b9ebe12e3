"""Tests of the library, :mod:`segxfer`: no database, no HTTP."""
