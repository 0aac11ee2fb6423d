"""Benchmarks that need the whole stack (simulate, collect, label, export) and print figures.

Sits above collector and labeler; nothing imports benchmarks but robolabel.py.
"""
