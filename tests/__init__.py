"""segxfer's tests: the library's in ``segxfer/`` (no database), the service's in ``segxferd/``."""
