"""Recorded data: episodes read from bags, transitions rebuilt from them, bag replay."""
