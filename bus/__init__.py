"""The bus contract shared by drivers, backend and console: messages, key table, session factory.

It imports nothing else of ours, so every side can depend on it without depending on each other.
"""
