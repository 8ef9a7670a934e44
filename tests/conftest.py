"""What every test module shares: the compiled programs of a module are freed when it ends.

The suite runs in one process, and XLA:CPU keeps every compiled program's machine code mapped;
without freeing them, a process that has compiled the whole suite's programs runs out of memory
maps (Linux's ``vm.max_map_count``, 65,530 by default) and the next compilation crashes. Freeing
them costs only the recompilation of a program a later module uses again.
"""

import gc
import os

import jax
import pytest

#: Where the map count after each module is written when set (to watch the limit).
MAPS_LOG = os.environ.get("MQVAE_TEST_MAPS_LOG")


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs(request):
    yield
    jax.clear_caches()
    gc.collect()
    if MAPS_LOG:
        with open("/proc/self/maps") as f, open(MAPS_LOG, "a") as log:
            log.write(f"{request.module.__name__} {sum(1 for _ in f)}\n")
