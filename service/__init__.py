"""archer service."""
