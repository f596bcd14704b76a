"""The simulated world: depth renderer, stereo noise, scenarios, simulated autopilot, campaigns."""
