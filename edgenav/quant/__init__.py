"""Quantization for EdgeNav-QE: NF4 (bitsandbytes) + LoRA (peft), INT8 w8a8, GPTQ 4-bit,
and the ONNX rewrite that turns quantized linears into onnxruntime's quantized operators.

``bnb_notice`` is imported first: it filters a harmless bitsandbytes log line, which must be in
place before any module here imports bitsandbytes."""

from edgenav.quant import bnb_notice  # noqa: F401  (first: see the docstring)
from edgenav.quant.checkpoint import load_quantized, save_quantized
from edgenav.quant.gptq import (
    GPTQLinear,
    GPTQWeight,
    gptq_quantize,
    gptq_quantize_model,
    rtn_quantize,
)
from edgenav.quant.int8 import (
    CLIP_METHODS,
    Int8Weight,
    QuantLinear,
    calibrate,
    quantize_model_int8,
    quantize_weight_int8,
)
from edgenav.quant.lora import add_lora, lora_layers, merge_lora
from edgenav.quant.modules import replace_module, select_linears
from edgenav.quant.nf4 import (
    NF4_CODE,
    NF4Weight,
    nf4_linear,
    nf4_module_bytes,
    nf4_stored_bytes,
    nf4_weight,
    quantize_model_nf4,
)
from edgenav.quant.onnx_ops import ONNX_SCHEMES, map_folded_weights, quantize_onnx_linears
from edgenav.quant.views import (
    STORED_BYTES,
    dequantized_copy,
    model_weight_bytes,
    quantized_weights,
    stored_bytes,
)

__all__ = [
    "STORED_BYTES",
    "model_weight_bytes",
    "stored_bytes",
    "load_quantized",
    "save_quantized",
    "CLIP_METHODS",
    "Int8Weight",
    "QuantLinear",
    "calibrate",
    "quantize_model_int8",
    "quantize_weight_int8",
    "GPTQLinear",
    "GPTQWeight",
    "gptq_quantize",
    "gptq_quantize_model",
    "rtn_quantize",
    "ONNX_SCHEMES",
    "dequantized_copy",
    "map_folded_weights",
    "quantize_onnx_linears",
    "quantized_weights",
    "NF4_CODE",
    "NF4Weight",
    "add_lora",
    "lora_layers",
    "merge_lora",
    "nf4_linear",
    "nf4_module_bytes",
    "nf4_stored_bytes",
    "nf4_weight",
    "quantize_model_nf4",
    "replace_module",
    "select_linears",
]
