"""How users configure the service: YAML files (read field by field, one-line errors) and
command-line flags."""
