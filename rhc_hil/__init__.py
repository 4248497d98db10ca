"""Command-line tools and the offline closed loop that tie the packages together."""
