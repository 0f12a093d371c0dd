"""Kinemesh application layer: the command line, the master server, the sensor daemon and the viewer adapter."""
