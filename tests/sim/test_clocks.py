

def test_each_stream_arrives_in_the_order_it_was_sent():
    """A controller's datagrams cross one switched path: no reordering within a stream (FIFO link)."""
    from fusiond.protocol.codec import decode
    from fusiond.sim import SimConfig, simulate

    s = simulate(5, 3.0, 2, SimConfig(imu_rate_hz=1000))
    last: dict = {}
    seen: set = set()
    for d in s.datagrams:
        m = decode(d.data)
        key = (d.stream, d.dev)
        if (key, m.seq) in seen:  # a duplicate copy may come later; it is not a reordering
            continue
        seen.add((key, m.seq))
        if key in last:
            assert m.seq > last[key], f"{key}: seq {m.seq} arrived after {last[key]}"
        last[key] = m.seq
