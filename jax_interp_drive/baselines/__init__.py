"""Recurrent baselines: DQN, DDPG, TD3 and SAC on the shared recurrent encoder (``recurrent.py``).

Each module implements the agent protocol of ``jax_interp_drive.algorithms``, which registers them.
"""
