"""The "savn_offline" backend: SAVN's published offline data, read and written."""
