"""The learning loop's pieces, one job each; ``trainer.run.Run`` puts them together.

- ``rundir``: a run directory's files (config, state, the per-round CSVs) and resume;
- ``start``: the demos, the reference returns, round 0's policy;
- ``segments``: a round's segments, and the automatic demo pairs;
- ``sources``: where labels come from (``LabelSource``, ``Answer``, ``TeacherLabels``);
- ``labelled``: the labels so far (``LabelledData``) and a round's quota;
- ``reward``: the reward ensemble's fit, and the live preview fit;
- ``ppo_round``: a round's PPO and its settings;
- ``evaluation``: a policy's true return, normalised;
- ``events``: what a run tells the world (``RunEvents``);
- ``pick``: the pick of the policy to ship by the learned reward (``selection.json``).
"""
