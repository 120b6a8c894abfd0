"""Imitation pre-training of the DHC network (`dhc-imitate`): behaviour cloning of a centralized
prioritized planner, then DAgger. The recipe that made the shipped model (models/dhc_default.md).

Read in this order: `planner` (the expert), `demos` (demonstrations and DAgger rollouts),
`config` (every setting), `losses` (one training batch), `workers` (making demonstrations, on Ray
actors too), `evaluation` (generated validation sets), `checkpoints`, `trainer` (the loop), `cli`.
"""
