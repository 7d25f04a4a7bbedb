"""Zenoh nodes: thin shells around the pure step functions (DESIGN.md data flow)."""
