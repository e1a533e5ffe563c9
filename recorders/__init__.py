"""The PyBullet physical twin: scenes, scripted task controllers with phase labels, sensor models.

This package is the only place that imports PyBullet. Its output is an
:class:`gsc_replay.logs.episode.EpisodeData`, which ``gsc_replay.logs.writer``
stores as an MCAP file.
"""
