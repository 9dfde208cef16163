import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _flush_denormals():
    torch.set_flush_denormal(True)


def cuda_devices() -> list[str]:
    return ["cuda"] if torch.cuda.is_available() else []
