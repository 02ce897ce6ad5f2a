import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny networks gain nothing from threads; one keeps the tests steady on a shared CPU."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
