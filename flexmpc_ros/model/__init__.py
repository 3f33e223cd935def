"""Nonlinear ERLS finite-element model of the flexible four-link mechanism and its linearization."""
