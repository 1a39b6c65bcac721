"""MAVLink, pure: the codec, the NED/FRD <-> ENU/FLU frames, the companion's vehicle logic and
failsafes, the autopilots' mode tables. Time is passed in; no sockets, no asyncio."""
