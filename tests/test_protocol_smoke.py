from fusiond.protocol.codec import decode, encode
from fusiond.protocol.messages import Imu


def test_imu_message_survives_encode_decode():
    m = Imu(1, 7, 123456, (0.0, 0.0, 9.81), (0.0, 0.1, -0.1), 123999)
    assert decode(encode(m)) == m
