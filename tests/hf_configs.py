"""Genuine Hugging Face config.json key sets (values as published on the Hub), as dicts.

Each mirrors the model's published config.json: the keys that make real configs hard to load
(dropout, tokenizer ids, nanotron flags, disabled sliding windows, longrope factors) included.
"""

LLAMA_3_1_8B = {  # meta-llama/Llama-3.1-8B
    "architectures": ["LlamaForCausalLM"], "attention_bias": False, "attention_dropout": 0.0,
    "bos_token_id": 128000, "eos_token_id": 128001, "hidden_act": "silu", "hidden_size": 4096,
    "initializer_range": 0.02, "intermediate_size": 14336, "max_position_embeddings": 131072,
    "mlp_bias": False, "model_type": "llama", "num_attention_heads": 32,
    "num_hidden_layers": 32, "num_key_value_heads": 8, "pretraining_tp": 1,
    "rms_norm_eps": 1e-05,
    "rope_scaling": {"factor": 8.0, "low_freq_factor": 1.0, "high_freq_factor": 4.0,
                     "original_max_position_embeddings": 8192, "rope_type": "llama3"},
    "rope_theta": 500000.0, "tie_word_embeddings": False, "torch_dtype": "bfloat16",
    "transformers_version": "4.43.0.dev0", "use_cache": True, "vocab_size": 128256,
}  # fmt: skip
SMOLLM2_135M = {  # HuggingFaceTB/SmolLM2-135M (Llama written by nanotron)
    "architectures": ["LlamaForCausalLM"], "attention_bias": False, "attention_dropout": 0.0,
    "bos_token_id": 0, "eos_token_id": 0, "hidden_act": "silu", "hidden_size": 576,
    "initializer_range": 0.041666666666666664, "intermediate_size": 1536,
    "is_llama_config": True, "max_position_embeddings": 8192, "model_type": "llama",
    "num_attention_heads": 9, "num_hidden_layers": 30, "num_key_value_heads": 3,
    "pretraining_tp": 1, "rms_norm_eps": 1e-05, "rope_interleaved": False, "rope_scaling": None,
    "rope_theta": 100000, "tie_word_embeddings": True, "torch_dtype": "bfloat16",
    "transformers_version": "4.40.1", "use_cache": True, "vocab_size": 49152,
}  # fmt: skip
MISTRAL_7B = {  # mistralai/Mistral-7B-v0.1
    "architectures": ["MistralForCausalLM"], "bos_token_id": 1, "eos_token_id": 2,
    "hidden_act": "silu", "hidden_size": 4096, "initializer_range": 0.02,
    "intermediate_size": 14336, "max_position_embeddings": 32768, "model_type": "mistral",
    "num_attention_heads": 32, "num_hidden_layers": 32, "num_key_value_heads": 8,
    "rms_norm_eps": 1e-05, "rope_theta": 10000.0, "sliding_window": 4096,
    "tie_word_embeddings": False, "torch_dtype": "bfloat16", "transformers_version": "4.34.0.dev0",
    "use_cache": True, "vocab_size": 32000,
}  # fmt: skip
QWEN2_7B = {  # Qwen/Qwen2-7B
    "architectures": ["Qwen2ForCausalLM"], "attention_dropout": 0.0, "bos_token_id": 151643,
    "eos_token_id": 151643, "hidden_act": "silu", "hidden_size": 3584,
    "initializer_range": 0.02, "intermediate_size": 18944, "max_position_embeddings": 131072,
    "max_window_layers": 28, "model_type": "qwen2", "num_attention_heads": 28,
    "num_hidden_layers": 28, "num_key_value_heads": 4, "rms_norm_eps": 1e-06,
    "rope_theta": 1000000.0, "sliding_window": 131072, "tie_word_embeddings": False,
    "torch_dtype": "bfloat16", "transformers_version": "4.37.2", "use_cache": True,
    "use_sliding_window": False, "vocab_size": 152064,
}  # fmt: skip
PHI_3_MINI_4K = {  # microsoft/Phi-3-mini-4k-instruct
    "_name_or_path": "Phi-3-mini-4k-instruct", "architectures": ["Phi3ForCausalLM"],
    "attention_dropout": 0.0,
    "auto_map": {"AutoConfig": "configuration_phi3.Phi3Config",
                 "AutoModelForCausalLM": "modeling_phi3.Phi3ForCausalLM"},
    "bos_token_id": 1, "embd_pdrop": 0.0, "eos_token_id": 32000, "hidden_act": "silu",
    "hidden_size": 3072, "initializer_range": 0.02, "intermediate_size": 8192,
    "max_position_embeddings": 4096, "model_type": "phi3", "num_attention_heads": 32,
    "num_hidden_layers": 32, "num_key_value_heads": 32, "original_max_position_embeddings": 4096,
    "pad_token_id": 32000, "resid_pdrop": 0.0, "rms_norm_eps": 1e-05, "rope_scaling": None,
    "rope_theta": 10000.0, "sliding_window": 2047, "tie_word_embeddings": False,
    "torch_dtype": "bfloat16", "transformers_version": "4.40.2", "use_cache": True,
    "attention_bias": False, "vocab_size": 32064,
}  # fmt: skip
_LONG = [1.0800000429153442, 1.1100000143051147, 1.1399999856948853, 1.340000033378601,
         1.5899999141693115, 1.600000023841858, 1.6200000047683716, 2.620000123977661,
         3.2300000190734863, 3.2300000190734863, 4.789999961853027, 7.400000095367432,
         7.700000286102295, 9.09000015258789, 12.199999809265137, 17.670000076293945,
         24.46000099182129, 28.57000160217285, 30.420001983642578, 30.840002059936523,
         32.590003967285156, 32.93000411987305, 42.320003509521484, 44.96000289916992,
         50.340003967285156, 50.45000457763672, 57.55000305175781, 57.93000411987305,
         58.21000289916992, 60.1400032043457, 62.61000442504883, 62.62000274658203,
         62.71000289916992, 63.1400032043457, 63.1400032043457, 63.77000427246094,
         63.93000411987305, 63.96000289916992, 63.970001220703125, 64.02999877929688,
         64.06999969482422, 64.08000183105469, 64.12000274658203, 64.41000366210938,
         64.4800033569336, 64.51000213623047, 64.52999877929688, 64.83999633789062]  # fmt: skip
_SHORT = [1.05, 1.05, 1.05, 1.1, 1.1, 1.1500000000000001, 1.2000000000000002,
          1.2500000000000002, 1.3000000000000003, 1.3500000000000003, 1.5000000000000004,
          2.000000000000001, 2.000000000000001, 2.000000000000001, 2.000000000000001,
          2.000000000000001, 2.000000000000001, 2.000000000000001, 2.000000000000001,
          2.000000000000001, 2.000000000000001, 2.000000000000001, 2.000000000000001,
          2.000000000000001, 2.000000000000001, 2.000000000000001, 2.000000000000001,
          2.000000000000001, 2.000000000000001, 2.000000000000001, 2.000000000000001,
          2.000000000000001, 2.0500000000000007, 2.0500000000000007, 2.0500000000000007,
          2.1000000000000005, 2.1000000000000005, 2.1000000000000005, 2.1500000000000004,
          2.1500000000000004, 2.3499999999999996, 2.549999999999999, 2.5999999999999988,
          2.5999999999999988, 2.7499999999999982, 2.849999999999998, 2.849999999999998,
          2.9499999999999975]  # fmt: skip
PHI_3_MINI_128K = {  # microsoft/Phi-3-mini-128k-instruct
    **PHI_3_MINI_4K, "_name_or_path": "Phi-3-mini-128k-instruct", "bos_token_id": 1,
    "max_position_embeddings": 131072, "original_max_position_embeddings": 4096,
    "rope_scaling": {"long_factor": _LONG, "short_factor": _SHORT, "type": "longrope"},
    "sliding_window": 262144,
}  # fmt: skip
GEMMA_2B = {  # google/gemma-2b
    "architectures": ["GemmaForCausalLM"], "attention_bias": False, "attention_dropout": 0.0,
    "bos_token_id": 2, "eos_token_id": 1, "head_dim": 256, "hidden_act": "gelu",
    "hidden_size": 2048, "initializer_range": 0.02, "intermediate_size": 16384,
    "max_position_embeddings": 8192, "model_type": "gemma", "num_attention_heads": 8,
    "num_hidden_layers": 18, "num_key_value_heads": 1, "pad_token_id": 0, "rms_norm_eps": 1e-06,
    "rope_scaling": None, "rope_theta": 10000.0, "torch_dtype": "bfloat16",
    "transformers_version": "4.38.0.dev0", "use_cache": True, "vocab_size": 256000,
}  # fmt: skip
GEMMA_2_9B = {  # google/gemma-2-9b
    "architectures": ["Gemma2ForCausalLM"], "attention_bias": False, "attention_dropout": 0.0,
    "attn_logit_softcapping": 50.0, "bos_token_id": 2, "cache_implementation": "hybrid",
    "eos_token_id": 1, "final_logit_softcapping": 30.0, "head_dim": 256,
    "hidden_act": "gelu_pytorch_tanh", "hidden_activation": "gelu_pytorch_tanh",
    "hidden_size": 3584, "initializer_range": 0.02, "intermediate_size": 14336,
    "max_position_embeddings": 8192, "model_type": "gemma2", "num_attention_heads": 16,
    "num_hidden_layers": 42, "num_key_value_heads": 8, "pad_token_id": 0,
    "query_pre_attn_scalar": 256, "rms_norm_eps": 1e-06, "rope_theta": 10000.0,
    "sliding_window": 4096, "sliding_window_size": 4096, "torch_dtype": "float32",
    "transformers_version": "4.42.0.dev0", "use_cache": True, "vocab_size": 256000,
}  # fmt: skip
GEMMA_2_2B = {  # google/gemma-2-2b
    **GEMMA_2_9B, "hidden_size": 2304, "intermediate_size": 9216, "num_attention_heads": 8,
    "num_hidden_layers": 26, "num_key_value_heads": 4, "torch_dtype": "float32",
    "transformers_version": "4.42.4",
}  # fmt: skip
GPT2 = {  # openai-community/gpt2
    "activation_function": "gelu_new", "architectures": ["GPT2LMHeadModel"], "attn_pdrop": 0.1,
    "bos_token_id": 50256, "embd_pdrop": 0.1, "eos_token_id": 50256, "initializer_range": 0.02,
    "layer_norm_epsilon": 1e-05, "model_type": "gpt2", "n_ctx": 1024, "n_embd": 768,
    "n_head": 12, "n_layer": 12, "n_positions": 1024, "resid_pdrop": 0.1,
    "summary_activation": None, "summary_first_dropout": 0.1, "summary_proj_to_labels": True,
    "summary_type": "cls_index", "summary_use_proj": True,
    "task_specific_params": {"text-generation": {"do_sample": True, "max_length": 50}},
    "vocab_size": 50257,
}  # fmt: skip
GPT_J_6B = {  # EleutherAI/gpt-j-6b
    "activation_function": "gelu_new", "architectures": ["GPTJForCausalLM"], "attn_pdrop": 0.0,
    "bos_token_id": 50256, "embd_pdrop": 0.0, "eos_token_id": 50256,
    "gradient_checkpointing": False, "initializer_range": 0.02, "layer_norm_epsilon": 1e-05,
    "model_type": "gptj", "n_embd": 4096, "n_head": 16, "n_inner": None, "n_layer": 28,
    "n_positions": 2048, "resid_pdrop": 0.0, "rotary": True, "rotary_dim": 64,
    "scale_attn_weights": True, "summary_activation": None, "summary_first_dropout": 0.1,
    "summary_proj_to_labels": True, "summary_type": "cls_index", "summary_use_proj": True,
    "task_specific_params": {"text-generation": {"do_sample": True, "max_length": 50,
                                                 "temperature": 1.0}},
    "tie_word_embeddings": False, "tokenizer_class": "GPT2Tokenizer",
    "transformers_version": "4.18.0.dev0", "use_cache": True, "vocab_size": 50400,
}  # fmt: skip
MIXTRAL_8X7B = {  # mistralai/Mixtral-8x7B-v0.1: refused (mixture of experts)
    **MISTRAL_7B, "architectures": ["MixtralForCausalLM"], "model_type": "mistral",
    "num_experts_per_tok": 2, "num_local_experts": 8, "sliding_window": None,
    "router_aux_loss_coef": 0.02, "rope_theta": 1000000.0,
}  # fmt: skip
