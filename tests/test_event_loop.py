import asyncio
import sys

import pytest

from offboard.app.app import run_event_loop


async def _loop_module() -> str:
    await asyncio.sleep(0)
    return type(asyncio.get_running_loop()).__module__


def test_the_app_runs_on_uvloop_where_it_is_installed():
    uvloop = pytest.importorskip("uvloop")
    assert run_event_loop(_loop_module()).startswith(uvloop.__name__)


def test_without_uvloop_the_app_runs_on_asyncio_s_own_loop(monkeypatch):
    monkeypatch.setitem(sys.modules, "uvloop", None)  # import uvloop raises ImportError
    assert run_event_loop(_loop_module()).startswith("asyncio")
