"""The "ai2thor" backend: the live AI2-THOR simulator."""
