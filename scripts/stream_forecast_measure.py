# Minimal WebSocket client (RFC 6455, text frames) for measuring the stream: no dependencies.
import socket, os, base64, json, struct, time, sys, threading
class WS:
    def __init__(self, host, port, path="/v1/stream"):
        self.s = socket.create_connection((host, port)); self.s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        key = base64.b64encode(os.urandom(16)).decode()
        self.s.sendall((f"GET {path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf: buf += self.s.recv(4096)
        self.buf = buf.split(b"\r\n\r\n", 1)[1]
    def send(self, obj):
        data = json.dumps(obj).encode(); mask = os.urandom(4)
        n = len(data); head = bytes([0x81])
        head += bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        self.s.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))
    def _read(self, n):
        while len(self.buf) < n: self.buf += self.s.recv(65536)
        out, self.buf = self.buf[:n], self.buf[n:]; return out
    def recv(self):
        while True:
            b0, b1 = self._read(2); n = b1 & 0x7f
            if n == 126: n = struct.unpack(">H", self._read(2))[0]
            elif n == 127: n = struct.unpack(">Q", self._read(8))[0]
            data = self._read(n)
            if b0 & 0x0f == 1: return json.loads(data)
def cpu(pid):
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
def vehicle(host, port, vid, extra, n, lat=None, rate=None, stop=None):
    c = WS(host, port); c.send({"type": "start", "vehicle_id": vid, **extra}); c.recv()
    t_next = time.time()
    for seq in range(1, n + 1):
        if stop is not None and stop.is_set(): break
        t0 = time.time()
        c.send({"type": "step", "seq": seq, "v": 1.0 + 1e-3 * (seq % 997), "theta": 1e-4 * (seq % 991)})
        while c.recv()["type"] != "moments": pass
        if lat is not None: lat.append(time.time() - t0)
        if rate: t_next += 1.0 / rate; time.sleep(max(0, t_next - time.time()))
if __name__ == "__main__":
    host, port, pid, mode = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    if mode == "cpu":  # CPU per step message, alert never reached vs none, sequential
        n = 3000
        for name, extra in [("no alert", {}), ("alert 1e6 m", {"alert": {"radius_m": 1e6}})]:
            c0 = cpu(pid); t0 = time.time(); vehicle(host, port, f"cpu-{name[:2]}-{time.time()}", extra, n)
            print(f"{name}: {1e6 * (cpu(pid) - c0) / n:.0f} µs server CPU per step message ({n} messages, {time.time()-t0:.1f} s)")
    else:  # honest p50/p99 of 20 vehicles at 10 Hz, with or without 4 hostile alert sockets
        hostile = int(sys.argv[5]); secs = 15
        stop = threading.Event(); lats = []; ts = []
        for i in range(hostile):
            ts.append(threading.Thread(target=vehicle, args=(host, port, f"hostile-{i}-{time.time()}", {"alert": {"radius_m": 1e6}}, 10**9, None, None, stop), daemon=True))
        for i in range(20):
            ts.append(threading.Thread(target=vehicle, args=(host, port, f"honest-{i}-{time.time()}", {}, secs * 10, lats, 10.0), daemon=True))
        for t in ts: t.start()
        for t in ts[hostile:]: t.join()
        stop.set()
        lats.sort(); p = lambda q: 1000 * lats[int(q * (len(lats) - 1))]
        print(f"hostile alert sockets {hostile}: honest replies {len(lats)}, p50 {p(0.5):.1f} ms, p99 {p(0.99):.1f} ms")
