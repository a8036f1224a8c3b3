"""meshimp control package."""
