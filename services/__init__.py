"""kinestream's services and tools; each subpackage is an app with its own entry point."""
