"""Process plumbing shared by every service: Zenoh sessions, command-line flags, settings."""
