"""Simulated CAN bus (socketcand-protocol hub, fault injection) and virtual drives."""
