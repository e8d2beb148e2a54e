"""Sans-I/O MAVLink protocol logic: consumes messages and ``now``, returns messages to send."""
