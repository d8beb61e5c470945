"""The densitrack HTTP service: FastAPI app, routes per area, errors, settings, workers."""

__version__ = "0.1.0"
