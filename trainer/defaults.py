"""Product settings chosen by the benchmark grid (kept in a light module: the worker and
the CLI import it without pulling in torch).

``PRODUCT_PPO_LR``: the learning rate ``preflab run`` and the worker fine-tune with.
SB3's 3e-4 (``PPOConfig``'s and ``RunConfig``'s default, the grid's baseline) made single
PPO updates reach an approximate KL of 0.5-13 and lost the expert-level policy within a
few rounds; 1e-4 kept it (docs/results.md: ``bc_pref`` against ``bc_pref+lowlr``;
docs/trainer.md, "Why PPO loses the policy it found").
"""

PRODUCT_PPO_LR = 1e-4
