"""The app's I/O: the MAVLink link, telemetry intake, camera frames, clocks and the asyncio app."""
