"""The per-slot simulation: feature selection (FS), the wireless channel, the digital twin and the error metrics.

Pure numeric code over arrays; nothing here touches the file system or knows about policies.
"""
