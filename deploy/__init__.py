"""archer deploy."""
