"""preflab's command line: the one place that knows both the server (app) and the trainer.

Each command imports its side lazily, so that ``preflab serve`` never loads torch.
"""

__version__ = "0.1.0"
