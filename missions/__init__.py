"""Mission scripts and campaign definitions."""
