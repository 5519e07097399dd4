"""Command-line tools: train, bag_eval, bag_info and the process launcher."""
