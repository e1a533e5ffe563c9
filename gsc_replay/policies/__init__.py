"""Transmission policies: what a sender may decide from what it knows (a :class:`~gsc_replay.env.SenderView`).

The non-learning baselines and PPDQN; nothing here holds the replay engine itself.
"""
