"""Fixtures of the task tests."""

import pytest

from vhr_jax import tasks


@pytest.fixture(params=list(tasks.Task), ids=lambda t: t.name.lower())
def task(request):
    return request.param
