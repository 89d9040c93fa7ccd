"""The exporter-emulator contract: a folder of segment graphs plus manifest.json.

``orin_emu`` never imports ``edgenav``; it reads what any exporter writes in this layout::

    DIR/manifest.json
    DIR/<segment>.onnx ...

manifest.json (format "orin-emu-segments/1")::

    {
      "format": "orin-emu-segments/1",
      "model": "openvla-7b",            # free text, echoed in reports
      "variant": "edgenav-qe",          # free text
      "precision": "nf4",               # how the weights in these graphs are stored
      "num_layers": 32,                 # decoder depth
      "exit_layers": [6, 12, 18],       # exit heads sit after these layers (1-based)
      "tokens": {"vision": 256, "prompt": 24},   # tokens each pass feeds the backbone
      "segments": [
        {"name": "vision", "role": "vision", "onnx": "vision.onnx", "params": 0},
        {"name": "embed", "role": "embed", "onnx": "embed.onnx", "params": 0},
        {"name": "decoder", "role": "decoder", "onnx": "decoder.onnx",
         "layers": [1, 2, ..., 32], "params": 0},     # one layer template run once per layer
        {"name": "exit_6", "role": "exit_head", "onnx": "exit_head.onnx", "after_layer": 6,
         "params": 0},
        {"name": "final", "role": "final_head", "onnx": "final_head.onnx", "params": 0},
        {"name": "lm_head", "role": "lm_head", "onnx": "lm_head.onnx", "params": 0}
      ]
    }

Roles: vision (image -> projected patch tokens), embed (token ids -> hidden), decoder (one
transformer layer; ``layers`` lists which layer indices it stands for), exit_head (hidden of the
last token -> action logits, ``after_layer``), final_head (final norm + action head), lm_head
(final norm + vocabulary projection, for token decoding). Several segments may share one ONNX
file. Segment graphs may have symbolic dims named ``seq`` (tokens in this pass) and ``past``
(tokens already in the KV cache); the emulator binds them per pass. ``params`` is the parameter
count of one instance of the segment (the exporter's count, for cross-checks). A segment may
carry its own ``precision`` (e.g. FP16 vision and heads beside an NF4 decoder); the emulator
prices it in that format unless the user asks for another.
"""
