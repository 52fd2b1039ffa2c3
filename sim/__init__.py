"""archer sim."""
