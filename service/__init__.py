"""corsair service: the runtime (registration engine, features, pipeline, HTTP API). No torch."""

__version__ = "0.5.0"
