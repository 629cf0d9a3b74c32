"""Settings every test shares, made before any test module imports torch."""
from __future__ import annotations

import os
import signal
from collections.abc import Iterator

import pytest

from lagat.cache import CACHE_DIR_ENV
from lagat.omp import passive_omp_wait

# The in-process tests train, evaluate and predict on torch's default pool (all cores). libgomp reads its wait
# policy once, when torch loads, and by default spins ~300,000 turns at every wait: on two shared cores the
# spinning threads took the cores the others needed, as in the CLIs, which set this before their torch import
# (lagat.omp). tests/test_reproduce.py's --threads 2 test, in this process: 33 s spinning, 17 s passive. The tests
# of that setting start their CLIs without any OMP_ variable.
passive_omp_wait(os.cpu_count())

# A suite started in the background by a non-interactive shell (`bash .ci/run &`, a runner's script) inherits SIGINT
# ignored, and so would every CLI it starts, which keeps it as it should: the Ctrl-C tests' interrupts never arrived
# (9 failed that way). Python's own handler here gives the children SIGINT's default again: an exec resets a handler
# to the default, an ignored signal stays ignored.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True, scope="session")
def dataset_cache_off_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The dataset cache of every test (and of the CLIs they start) in a temp folder, never the user's real one
    (its default, ``~/.cache/lagat-merge-testbed``); shared by the session, as the cache is by a user's runs."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(CACHE_DIR_ENV, str(tmp_path_factory.mktemp("dataset-cache")))
        yield
