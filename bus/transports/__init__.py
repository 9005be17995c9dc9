"""How messages move: the Transport interface (transport.py) and its backends — in one process
(inproc), Eclipse Zenoh (zenoh_transport), same-host POSIX message queues (mq_transport), CAN
(can_transport) — and fault injection wrapped around any of them (faults)."""
