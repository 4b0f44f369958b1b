"""Example plug-ins: what a researcher writes to try their own algorithm in scout's fleet."""
