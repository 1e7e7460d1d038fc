"""Shared, non-pure parts of ler-precoder: configuration files and the basis store."""
