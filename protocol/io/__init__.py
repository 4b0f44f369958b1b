"""The I/O half of ``protocol/``: Zenoh sessions (``transport``), the robots' side of the lock-step
(``lockstep``, asyncio) and the Rerun recording (``recording``). The rest of ``protocol/`` is pure."""
