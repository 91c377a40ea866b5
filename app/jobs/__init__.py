"""Training and evaluation jobs launched from the dashboard: a SQLite store, a runner that starts
them as processes of the `ledpretext` CLI, the forms that configure them, and readers of what
they write while they run.
"""
