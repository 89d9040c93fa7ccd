"""orin_emu: a discrete-event Jetson Orin emulator fed by ONNX op traces (knows nothing of navigation)."""
