"""Command-line tools: train, bag_eval and the process launcher."""
