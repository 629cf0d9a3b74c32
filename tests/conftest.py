"""Settings every test shares."""
from __future__ import annotations

from collections.abc import Iterator

import pytest

from lagat.cache import CACHE_DIR_ENV


@pytest.fixture(autouse=True, scope="session")
def dataset_cache_off_home(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The dataset cache of every test (and of the CLIs they start) in a temp folder, never the user's real one
    (its default, ``~/.cache/lagat-merge-testbed``); shared by the session, as the cache is by a user's runs."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(CACHE_DIR_ENV, str(tmp_path_factory.mktemp("dataset-cache")))
        yield
