"""The world's process shells: the world process (``process``) and the scripted fleet (``scripted_fleet``).
The rest of ``world/`` is pure (no Zenoh, asyncio or Rerun)."""
