// Host contract program: drives fusion_wire from stdin commands, prints results on stdout.
// Built and run by tests/firmware/test_contract.py, which decodes the output with
// fusiond.protocol.codec.decode.  One command per line; every answer is one line.
//
//   imu  DEV SEQ TS TX ax ay az gx gy gz          -> datagram hex
//   dmpq DEV SEQ TS TX w x y z                    -> datagram hex
//   raw  AFS FS BX BY BZ DEV SEQ TS TX REGS28HEX  -> datagram hex (a, g converted from registers)
//   fifo DEV SEQ TS TX PACKET84HEX                -> datagram hex, or "reject" (full Q30 quaternion)
//   q30  PACKET84HEX                              -> "w x y z" (dmp_quaternion), or "reject"
//   hi16 PACKET84HEX                              -> "w x y z" (the high-16-bit variant), or "reject"
//   temp RAW                                      -> degC
//   slip HEX                                      -> framed hex
//   unslip CAP HEX                                -> "frames HEX1 HEX2 ..." ("-" for none)
//   cfg  RATE DLPF AFS FS                         -> "n RR=VV ... rate=HZ" or "n 0"
//   remap M0 M1 M2 x y z                          -> "x y z" or "bad"
//   bias N RAW28HEX...                            -> "bx by bz ready"
//   crc  HEX                                      -> CRC-16/CCITT-FALSE, 4 hex digits
//   frame HEX                                     -> serial frame hex (SLIP of body + CRC)
//   logframe TEXT...                              -> serial frame hex of a log line
//   unframe HEX                                   -> "frames BODY1 ..." CRC-checked ("badcrc" in place of a bad one)
//   seqafter LASTSEQ LASTTS TS PERIOD             -> seq
//   led MODE CODE MS                              -> 0 or 1
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <sstream>
#include <string>
#include <vector>

#include "fusion_wire.h"

static std::vector<uint8_t> unhex(const std::string& s) {
  std::vector<uint8_t> out;
  for (size_t i = 0; i + 1 < s.size(); i += 2) out.push_back(static_cast<uint8_t>(strtoul(s.substr(i, 2).c_str(), nullptr, 16)));
  return out;
}

static void print_hex(const uint8_t* p, size_t n) {
  for (size_t i = 0; i < n; ++i) printf("%02x", p[i]);
}

static fw::Header header(std::istringstream& in) {
  unsigned dev;
  unsigned long seq;
  unsigned long long ts, tx;
  in >> dev >> seq >> ts >> tx;
  return fw::Header{static_cast<uint8_t>(dev), static_cast<uint32_t>(seq), ts, tx};
}

static void answer(const uint8_t* buf, size_t n) {
  if (n == 0) printf("overflow");
  print_hex(buf, n);
  printf("\n");
}

int main() {
  char text[4096];
  while (fgets(text, sizeof text, stdin)) {
    std::istringstream in(text);
    std::string cmd;
    in >> cmd;
    uint8_t buf[fw::kMaxDatagram];
    if (cmd == "imu") {
      fw::Header h = header(in);
      float a[3], g[3];
      in >> a[0] >> a[1] >> a[2] >> g[0] >> g[1] >> g[2];
      answer(buf, fw::encode_imu(buf, sizeof buf, h, a, g));
    } else if (cmd == "dmpq") {
      fw::Header h = header(in);
      float q[4];
      in >> q[0] >> q[1] >> q[2] >> q[3];
      answer(buf, fw::encode_dmp(buf, sizeof buf, h, q));
    } else if (cmd == "raw") {
      unsigned afs, fs;
      float bias[3];
      in >> afs >> fs >> bias[0] >> bias[1] >> bias[2];
      fw::Header h = header(in);
      std::string hex;
      in >> hex;
      std::vector<uint8_t> regs = unhex(hex);
      fw::RawSample s = fw::parse_raw(regs.data());
      float a[3], g[3];
      fw::raw_to_si(s, fw::AccelRange(afs), fw::GyroRange(fs), bias, a, g);
      answer(buf, fw::encode_imu(buf, sizeof buf, h, a, g));
    } else if (cmd == "fifo" || cmd == "q30" || cmd == "hi16") {
      fw::Header h{};
      if (cmd == "fifo") h = header(in);
      std::string hex;
      in >> hex;
      std::vector<uint8_t> pkt = unhex(hex);
      pkt.resize(fw::kDmpPacketSize);
      float q[4];
      bool ok = cmd == "hi16" ? fw::dmp_quaternion_hi16(pkt.data(), q) : fw::dmp_quaternion(pkt.data(), q);
      if (!ok) {
        printf("reject\n");
      } else if (cmd == "fifo") {
        answer(buf, fw::encode_dmp(buf, sizeof buf, h, q));
      } else {
        printf("%.9g %.9g %.9g %.9g\n", q[0], q[1], q[2], q[3]);
      }
    } else if (cmd == "temp") {
      int raw;
      in >> raw;
      printf("%.6f\n", fw::raw_temperature_c(static_cast<int16_t>(raw)));
    } else if (cmd == "slip") {
      std::string hex;
      in >> hex;
      std::vector<uint8_t> p = unhex(hex);
      std::vector<uint8_t> out(2 * p.size() + 2);
      answer(out.data(), fw::slip_encode(p.data(), p.size(), out.data(), out.size()));
    } else if (cmd == "unslip") {
      size_t cap;
      std::string hex;
      in >> cap >> hex;
      std::vector<uint8_t> frame(cap), p = unhex(hex);
      fw::SlipDecoder d = fw::slip_decoder(frame.data(), cap);
      printf("frames");
      bool any = false;
      for (uint8_t b : p) {
        size_t n = fw::slip_feed(d, b);
        if (n) {
          printf(" ");
          print_hex(frame.data(), n);
          any = true;
        }
      }
      printf(any ? "\n" : " -\n");
    } else if (cmd == "cfg") {
      unsigned rate, dlpf, afs, fs;
      in >> rate >> dlpf >> afs >> fs;
      fw::RegWrite w[16];
      float hz = 0;
      size_t n = fw::raw_config(rate, dlpf, fw::AccelRange(afs), fw::GyroRange(fs), w, 16, &hz);
      printf("%zu", n);
      for (size_t i = 0; i < n; ++i) printf(" %02X=%02X", w[i].reg, w[i].value);
      if (n) printf(" rate=%.6f", hz);
      printf("\n");
    } else if (cmd == "remap") {
      int m[3];
      float v[3], o[3];
      in >> m[0] >> m[1] >> m[2] >> v[0] >> v[1] >> v[2];
      int8_t map[3] = {int8_t(m[0]), int8_t(m[1]), int8_t(m[2])};
      if (fw::remap_axes(v, map, o))
        printf("%.9g %.9g %.9g\n", o[0], o[1], o[2]);
      else
        printf("bad\n");
    } else if (cmd == "bias") {
      unsigned n;
      in >> n;
      fw::GyroBias b = fw::gyro_bias(n);
      std::string hex;
      while (in >> hex) fw::gyro_bias_add(b, fw::parse_raw(unhex(hex).data()));
      printf("%.9g %.9g %.9g %d\n", b.bias_lsb[0], b.bias_lsb[1], b.bias_lsb[2], b.ready ? 1 : 0);
    } else if (cmd == "crc") {
      std::string hex;
      in >> hex;
      std::vector<uint8_t> p = unhex(hex);
      printf("%04x\n", fw::crc16_ccitt(p.data(), p.size()));
    } else if (cmd == "frame" || cmd == "logframe") {
      std::vector<uint8_t> out(fw::kMaxSerialFrame);
      size_t n;
      if (cmd == "frame") {
        std::string hex;
        in >> hex;
        std::vector<uint8_t> p = unhex(hex);
        n = fw::serial_frame(p.data(), p.size(), out.data(), out.size());
      } else {
        std::string text;
        std::getline(in >> std::ws, text);
        n = fw::serial_log_frame(text.c_str(), out.data(), out.size());
      }
      answer(out.data(), n);
    } else if (cmd == "unframe") {
      std::string hex;
      in >> hex;
      std::vector<uint8_t> frame(fw::kMaxDatagram + fw::kCrcSize), p = unhex(hex);
      fw::SlipDecoder d = fw::slip_decoder(frame.data(), frame.size());
      printf("frames");
      for (uint8_t b : p) {
        size_t n = fw::slip_feed(d, b);
        if (!n) continue;
        size_t body = fw::serial_frame_check(frame.data(), n);
        printf(" ");
        if (body)
          print_hex(frame.data(), body);
        else
          printf("badcrc");
      }
      printf("\n");
    } else if (cmd == "seqafter") {
      unsigned long last;
      unsigned long long last_ts, ts;
      unsigned long period;
      in >> last >> last_ts >> ts >> period;
      printf("%lu\n", static_cast<unsigned long>(fw::seq_after(static_cast<uint32_t>(last), last_ts, ts,
                                                                 static_cast<uint32_t>(period))));
    } else if (cmd == "led") {
      unsigned mode, code, ms;
      in >> mode >> code >> ms;
      printf("%d\n", fw::led_level(fw::LedMode(mode), static_cast<uint8_t>(code), ms) ? 1 : 0);
    } else if (!cmd.empty()) {
      printf("unknown %s\n", cmd.c_str());
    }
    fflush(stdout);
  }
  return 0;
}
