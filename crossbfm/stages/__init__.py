"""Pipeline stages, one module each. The ordered graph is :data:`crossbfm.pipeline.registry.DEFAULT_STAGES`.

Stage modules are light to import (heavy libraries load inside the methods that need them), so
listing or planning the graph costs milliseconds.
"""
