"""Device interfaces, the driver registry and the real backends (sim twins live in ``sim/``)."""
