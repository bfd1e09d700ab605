"""The winter following loop: its loop, metrics and command."""
