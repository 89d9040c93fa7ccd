"""orin_emu: a discrete-event Jetson Orin emulator fed by ONNX op traces.

It knows nothing of navigation: models reach it as ONNX graphs and a manifest.
"""
