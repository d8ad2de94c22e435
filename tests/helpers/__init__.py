"""Helper modules the tests import (``from helpers.ddp_runs import torchrun``); not tests."""
