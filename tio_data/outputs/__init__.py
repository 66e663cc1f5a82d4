"""The files of a build folder, written by the pipeline's finalize: manifest, dataset
card, features, leakage check, plan report; reading shards and build folders back."""
