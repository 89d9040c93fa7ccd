"""Silence the one bitsandbytes log line known to be harmless, and say it once under --debug.

On CPUs with AVX512-BF16, importing bitsandbytes tries to fetch a fused CPU ``gemm_4bit``
kernel from the Hugging Face hub (``kernels-community``); offline, or without the ``kernels``
package, it logs "Failed to load CPU gemm_4bit_forward from kernels-community ..." and uses its
own CPU kernel, which computes the same result (slower). Printed on every export, the line
made no error one line. Importing this module (``edgenav.quant`` does so first, before any of
its modules imports bitsandbytes) filters that record and re-logs it at DEBUG on the
``edgenav`` logger, which ``edgenav --debug`` shows.
"""

import logging

BNB_LOGGER = "bitsandbytes.backends.cpu.ops"  # where bitsandbytes logs it
HARMLESS = "Failed to load CPU gemm_4bit_forward from kernels-community"


class KnownHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if not message.startswith(HARMLESS):
            return True
        logging.getLogger("edgenav").debug(
            "bitsandbytes uses its plain CPU 4-bit kernel (same results) because: %s", message
        )
        return False


logging.getLogger(BNB_LOGGER).addFilter(KnownHarmless())
