"""The shared fake model honours the simulator's contract (``orin_emu.manifest.SimModel``)."""

from pathlib import Path

import orin_emu
from orin_emu.manifest import SimModel
from orin_emu.runtime import get_runtime
from orin_emu.segments import SegmentedModel

DECODE_GRAPHS = Path(orin_emu.__file__).parent / "data" / "decode_graphs"


def test_fake_kernels_are_affine_in_past(fake_model):
    """The decoder's costs grow linearly with the KV length (what interpolation relies on)."""
    m = fake_model()
    mlc = get_runtime("mlc")
    a, b, c = (m.kernels("decoder", seq=1, past=p, runtime=mlc) for p in (10, 20, 30))
    for ka, kb, kc in zip(a, b, c, strict=True):
        assert kb.flops - ka.flops == kc.flops - kb.flops
        assert kb.bytes_read - ka.bytes_read == kc.bytes_read - kb.bytes_read
    assert c[2].flops > a[2].flops


def test_fake_and_segmented_model_implement_the_protocol(fake_model):
    assert isinstance(fake_model(), SimModel)
    assert isinstance(SegmentedModel.load(DECODE_GRAPHS / "llama-3.2-1b"), SimModel)
    assert not isinstance(object(), SimModel)
