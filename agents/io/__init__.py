"""The robot's process shell (``process``): robot cores over Zenoh. The rest of ``agents/`` is pure."""
