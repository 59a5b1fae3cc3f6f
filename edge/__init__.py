"""Grain-bag dimensioning station: capture, measure, publish."""

__version__ = "0.1.0"
