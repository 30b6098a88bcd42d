"""Byte-level emulators of the Hokuyo, the XSens MTi-G and the MikroKopter FlightCtrl."""
