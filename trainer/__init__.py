"""preflab's learning side: demos, behavioural cloning, clips, reward model, PPO, teachers.

Imports nothing from ``app`` except its data layer (models, db, settings), and only in
the worker. Everything else here is usable from plain Python without a database.
"""
