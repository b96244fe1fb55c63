"""The simulated plant (amplifier → hysteresis → creep → mechanics → sensor) and the virtual devices
behind each transport, so every driver and the daemon run end to end without hardware."""
