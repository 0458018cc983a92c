"""The scene backends of NavigationEnv: one package each, built by name (config.BACKEND_MODULES)."""
