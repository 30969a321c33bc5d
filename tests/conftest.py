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


def base_node_402(net, node_id, eds):
    """A ``canopen.BaseNode402`` (the library's own CiA 402 master) from the EDS on ``net``,
    with the library's waits lengthened: the machine is shared (2 CPUs, many test runs)."""
    import canopen

    d = canopen.BaseNode402(node_id, eds)
    net.add_node(d)
    d.sdo.RESPONSE_TIMEOUT = 1.0
    d.TIMEOUT_SWITCH_STATE_FINAL, d.TIMEOUT_SWITCH_STATE_SINGLE = 5.0, 2.0
    d.TIMEOUT_CHECK_TPDO, d.TIMEOUT_SWITCH_OP_MODE = 1.0, 2.0
    return d
