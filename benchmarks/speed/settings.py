"""The settings every library trains with, the same for td3, SB3 and SBX; and the peers."""

HIDDEN = (256, 256)
BATCH = 256
POLICY_DELAY = 2
LR = 3e-4
BUFFER = 1_000_000
EXPL_NOISE = 0.1
PEERS = {"sb3": "Stable-Baselines3", "sbx": "SBX"}
