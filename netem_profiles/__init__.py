"""netem_profiles."""
