"""The summer mapping flight: its loop, metrics and command."""
