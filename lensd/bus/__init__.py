"""The zenoh bus: the session adapter and the message protocol every client shares."""
