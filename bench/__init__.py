"""Benchmarks (not tests): ``make bench`` runs them and prints markdown tables."""
