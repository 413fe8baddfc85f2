"""Dueling Double DQN with prioritized replay and a distance curriculum (needs the ``train`` extra)."""
