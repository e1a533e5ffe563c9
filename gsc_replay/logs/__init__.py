"""Log input and output: the episode format (ROS 2 messages in MCAP) and its readers.

Only this package, the sweep's results store and the report touch the file system.
"""
