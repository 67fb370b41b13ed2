"""The simulated world behind the serial ports: device emulators on ptys, physics, launcher."""
