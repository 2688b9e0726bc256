"""The controller's end of the link for gateway tests: a TCP server speaking proto/WIRE.md."""

import socket
import time

from cellguard.runtime import wire


class FakeControllerPeer:
    """The controller's end of the link: accepts the gateway, collects its speed frames."""

    def __init__(self):
        self.server = socket.socket()
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        self.server.settimeout(20)
        self.port = self.server.getsockname()[1]
        self.conn = None
        self.parser = None
        self.stamped = []   # (monotonic receive time, frame)

    def accept(self):
        self.conn, _ = self.server.accept()
        self.conn.settimeout(0.05)
        self.parser = wire.FrameParser(expected_types=(wire.MSG_SPEED,))

    def frames(self, duration_s):
        out = []
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                data = self.conn.recv(4096)
            except socket.timeout:
                continue
            if not data:
                break
            now = time.monotonic()
            frames = self.parser.feed(data)
            self.stamped += [(now, f) for f in frames]
            out += frames
        return out

    def start_reader(self):
        """Read continuously in a thread, stamping each frame on arrival (``stamped``)."""
        import threading

        self._reading = True

        def loop():
            while self._reading:
                self.frames(0.05)

        self._reader = threading.Thread(target=loop, daemon=True)
        self._reader.start()

    def stop_reader(self):
        self._reading = False
        self._reader.join()

    def send_joints(self, seq):
        self.conn.sendall(wire.encode_joint_position(wire.JointPositionFrame.from_joints(seq, [0.0] * 6)))


