"""Shared test setup: hypothesis profiles.

``quick`` (default) keeps the normal suite fast; ``thorough`` runs >= 1000 examples per property:
    pytest -m stability --hypothesis-profile=thorough
"""
from hypothesis import HealthCheck, settings

settings.register_profile("quick", max_examples=60, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("quick")


def canopen_master_on(emu, channel):
    """Context manager: ``emu`` served on the virtual bus ``channel`` (an EmulatorThread) and a
    connected ``canopen.Network`` on it; yields the network, closes both afterwards."""
    import contextlib
    import time

    import canopen

    from hil.emulator import EmulatorThread

    @contextlib.contextmanager
    def run():
        th = EmulatorThread(emu, channel).start()
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel, receive_own_messages=False)
        time.sleep(0.05)
        try:
            yield net
        finally:
            net.disconnect()
            th.stop()
    return run()
