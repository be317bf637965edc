"""Contracts shared by the server (``app/``) and the trainer (``trainer/``): importable by
both sides without torch, numpy or MuJoCo."""
