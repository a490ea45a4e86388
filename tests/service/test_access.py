"""Allowlist decisions and subscription leases with explicit times (no sleeping)."""

from fusiond.service.access import AllowList, LeaseTable, SenderPolicy

S = 1_000_000
A = ("127.0.0.1", 5000)
B = ("127.0.0.1", 5001)
C = ("127.0.0.2", 6000)


def test_allowlist_admits_members_and_refuses_others():
    al = AllowList(["192.168.50.0/24", "10.0.0.7", "::1/128"])
    assert al.allows("192.168.50.21") and al.allows("10.0.0.7") and al.allows("::1")
    assert not al.allows("192.168.51.1") and not al.allows("10.0.0.8") and not al.allows("127.0.0.1")
    assert not al.allows("not-an-address")


def test_ipv4_mapped_sources_from_a_dual_stack_socket_match_ipv4_networks():
    assert AllowList(["127.0.0.0/8"]).allows("::ffff:127.0.0.1")


def test_allowlist_cache_is_bounded():
    al = AllowList(["10.0.0.0/8"], cache_size=8)
    for i in range(100):
        al.allows(f"192.168.0.{i}")
    assert len(al._cache) <= 8
    assert al.allows("10.1.2.3")


def test_sender_policy_is_per_stream():
    pol = SenderPolicy(imu=["10.0.0.1"], dmp=["10.0.0.1"], pos=["10.0.0.2"])
    assert pol.may_send_any("10.0.0.2") and not pol.may_send_any("10.0.0.3")
    assert pol.may_send("pos", "10.0.0.2") and not pol.may_send("imu", "10.0.0.2")


def test_lease_lasts_five_seconds_after_the_last_sub():
    t = LeaseTable()
    assert t.subscribe(A, None, 0) is None
    assert t.targets(3) == (A,)
    assert t.subscribe(A, None, 4 * S) is None  # renewal
    assert t.expire(8 * S + 999_999) == 0 and t.targets(3) == (A,)
    assert t.expire(9 * S) == 1
    assert t.targets(3) == () and len(t) == 0


def test_dev_filter_selects_the_stylus():
    t = LeaseTable()
    t.subscribe(A, 1, 0)
    t.subscribe(B, None, 0)
    assert t.targets(1) == (A, B)
    assert t.targets(2) == (B,)


def test_client_with_two_filters_gets_each_pose_once():
    t = LeaseTable()
    t.subscribe(A, 1, 0)
    t.subscribe(A, None, 0)
    assert t.targets(1) == (A,) and len(t) == 1


def test_unsub_ends_the_lease_at_once():
    t = LeaseTable()
    t.subscribe(A, 1, 0)
    t.subscribe(A, 2, 0)
    assert t.unsubscribe(A, 2) == 1 and t.targets(2) == () and t.targets(1) == (A,)
    assert t.unsubscribe(A) == 1 and t.targets(1) == ()


def test_cap_refuses_new_clients_but_renews_existing_ones():
    t = LeaseTable(max_subscribers=2)
    assert t.subscribe(A, None, 0) is None
    assert t.subscribe(B, None, 0) is None
    assert t.subscribe(C, None, 0) == "too_many_subscribers"
    assert t.subscribe(A, 4, S) is None  # an existing client may add a filter
    assert t.subscribe(C, None, 6 * S) is None  # A and B expired at 5 s, A's dev-4 lease at 6 s


def test_retain_drops_clients_no_longer_allowed():
    t = LeaseTable()
    t.subscribe(A, None, 0)
    t.subscribe(C, None, 0)
    assert t.retain(lambda addr: addr[0] == "127.0.0.1") == 1
    assert t.targets(0) == (A,)
