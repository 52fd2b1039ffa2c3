"""archer dashboard."""
