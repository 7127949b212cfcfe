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


@pytest.fixture(autouse=True)
def _fresh_reuse_memo():
    """The process's memo of KD-BIRL training sets (kdbirl.reuse) starts empty in every test,
    so a test that patches how sets are built never gets one an earlier test stored."""
    from kdbirl.reuse import SHARED

    SHARED.clear()
    yield
    SHARED.clear()
