"""scenegraph."""
