"""The multi-scene testbed: an env with exact values V(h, M), and the study of the critics on it."""
