"""Readers and writers, one module per format; schemas are checked on read."""
