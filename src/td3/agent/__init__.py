"""The math and the data it learns from: config and presets, networks, the update, observation
normalization, the host and device replay buffers. Imports nothing of td3 but ``td3.errors``."""
