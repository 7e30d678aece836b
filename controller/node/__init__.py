"""The node runtime on the bus: frames, modes, the cycle, the clock and the run loop."""
