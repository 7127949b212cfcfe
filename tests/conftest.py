import pyro
import pytest


from kdbirl.threads import use_single_thread


@pytest.fixture(autouse=True)
def _isolate_pyro():
    """Pyro's global parameter store is cleared around every test (Pyro's own habit)."""
    pyro.clear_param_store()
    yield
    pyro.clear_param_store()


@pytest.fixture(autouse=True)
def _few_threads():
    use_single_thread()
