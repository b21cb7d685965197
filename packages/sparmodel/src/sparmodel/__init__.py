"""sparmodel."""
