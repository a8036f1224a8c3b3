"""meshimp bridge package."""
