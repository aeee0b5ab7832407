"""The on-vessel daemon: its config section, rotating logs, health/status, systemd notify."""
