"""meshimp hw_sim package."""
