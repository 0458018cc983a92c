"""The "miniworld" backend: seeded MiniWorld scenes, rendered headless."""
