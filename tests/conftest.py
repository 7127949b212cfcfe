import pyro
import pytest
import torch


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


@pytest.fixture(scope="module")
def fig1_expert():
    """The paper's Figure 1 problem: 4x4 linear reward, beta = (-1, 1), 30 optimal expert pairs."""
    from kdbirl import LinearReward, expert_demonstrations
    from kdbirl.envs import gridworld_model

    model = gridworld_model(4)
    family = LinearReward(model)
    expert = expert_demonstrations(model, family.rewards(torch.tensor([-1.0, 1.0], dtype=torch.float64)), 30,
                                   horizon=8, seed=0)
    return model, family, expert
