"""``python -m td3``: the td3 command."""

from td3.cli import main

main()
