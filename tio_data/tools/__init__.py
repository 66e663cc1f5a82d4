"""Tools run on a finished build: validate, box-language export, FiftyOne dataset,
inspect report and plots, JSON schemas."""
