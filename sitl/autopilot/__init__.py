"""Flight-controller emulation: attitude controllers, mixer, climb-rate loop and the autopilot flavours."""
