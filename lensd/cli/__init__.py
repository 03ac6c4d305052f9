"""The command line: every ``lensd`` command."""
