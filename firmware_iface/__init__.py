"""Serial protocol to the ESP32-C3 elbow controllers, servo gateway and firmware emulator."""
