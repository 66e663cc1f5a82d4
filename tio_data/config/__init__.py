"""The build configuration: the recipe model and its guarded YAML loader."""
