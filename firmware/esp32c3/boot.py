"""Runs first at power-up: nothing to set up (no Wi-Fi, no filesystem changes); main.py starts
the firmware."""
