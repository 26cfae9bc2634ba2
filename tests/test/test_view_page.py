"""The page `speech-hand view` serves, in a real browser (headless Chromium over CDP).

A live hand_sim + hand_driver, a trajectory source and a stand-in for traj_cnn's
/traj_cnn/utterance events; the page must show the five fingers, follow a published
trajectory, list the word, set a parameter through the node and show a refusal's reason.
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
import socket
import struct
import sys
import threading
import time

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("foxglove")
from speech_hand_tests.cdp import Browser, chromium_path  # noqa: E402
from speech_hand_tests.processes import (  # noqa: E402
    ManagedProcess,
    node_process,
    python_process,
    wait_for,
)
from speech_hand_tests.websocket import BINARY, TEXT, WebSocket  # noqa: E402

if chromium_path() is None:
    pytest.skip("chromium is not installed (apt-get install chromium): the browser test "
                "of the view page is skipped", allow_module_level=True)

UTTERANCES = """
import sys, threading, rclpy
from hand_msgs.msg import UtteranceEvent
rclpy.init()
node = rclpy.create_node("utterance_stand_in", start_parameter_services=False)
pub = node.create_publisher(UtteranceEvent, "/traj_cnn/utterance", 10)
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
print("ready", flush=True)
while not stop.is_set():  # one event a second until told: the page shows it whenever it subscribes
    msg = UtteranceEvent(nearest_word="three", nearest_distance=0.12, decision="command",
                         speaker_score=float("nan"), speaker_score_normalised=float("nan"),
                         duration_s=0.6, inference_ms=9.0, latency_ms=41.0,
                         output=[0.9, 0.1, 0.1, 0.1, 0.9], published=[1.0, 0.0, 0.0, 0.0, 1.0])
    msg.header.stamp = node.get_clock().now().to_msg()
    pub.publish(msg)
    rclpy.spin_once(node, timeout_sec=1.0)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fingers(browser: Browser) -> dict[str, float]:
    """The finger positions the page is drawing."""
    return browser.evaluate("""Object.fromEntries([...document.querySelectorAll('#hand .finger')]
        .map(f => [f.dataset.finger, Number(f.dataset.position)]))""")


def param_row(browser: Browser, name: str) -> dict | None:
    """The page's row of one parameter: its value and its message."""
    return browser.evaluate(f"""(() => {{
        const r = document.querySelector('[data-param="{name}"]');
        return r && {{value: r.dataset.value, input: r.querySelector('input').value,
                      message: r.querySelector('.message').textContent,
                      error: r.querySelector('.message').classList.contains('error')}};
    }})()""")


def set_from_page(browser: Browser, name: str, text: str) -> None:
    """Type ``text`` into the parameter's field and press its Set button."""
    browser.evaluate(f"""(() => {{
        const r = document.querySelector('[data-param="{name}"]');
        const i = r.querySelector('input');
        i.value = {json.dumps(text)};
        i.dispatchEvent(new Event('input'));
        r.querySelector('button').click();
    }})()""")


def param_get(tmp_path, node: str, name: str) -> str:
    p = ManagedProcess([sys.executable, "-m", "speech_hand_cli.cli", "param", "get", node, name,
                        "--hide-type"], tmp_path, f"param_get_{time.monotonic_ns()}")
    p.proc.wait(timeout=60)
    out = p.output().strip()
    p.stop()
    return out


def test_the_page_shows_the_hand_words_and_sets_parameters(tmp_path):
    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim",
                       ros_args=["-p", "rate_hz:=50.0"])
    driver = node_process("hand_driver", "hand_driver_node", tmp_path, "hand_driver")
    source = ManagedProcess([sys.executable, "-u", "-m", "speech_hand_tests.trajectory_source"],
                            tmp_path, "trajectory_source", stdin=True)
    words = python_process(UTTERANCES, tmp_path, "utterances", stdin=True)
    ws_port, http_port = free_port(), free_port()
    view = ManagedProcess([sys.executable, "-m", "speech_hand_cli.cli", "view", "--port",
                           str(ws_port), "--http-port", str(http_port)], tmp_path, "view")
    browser = None
    try:
        assert wait_for(lambda: f"http://localhost:{http_port}/" in view.output(), 60), (
            view.output())
        browser = Browser(tmp_path / "chromium")
        browser.navigate(f"http://127.0.0.1:{http_port}/")
        assert wait_for(lambda: browser.evaluate(
            "document.querySelectorAll('#hand .finger').length") == 5, 30)
        assert wait_for(lambda: browser.evaluate(
            "document.getElementById('connection').textContent").startswith("live"), 30), (
            browser.evaluate("document.getElementById('connection').textContent"),
            view.output())
        # the hand streams: the page draws joint states (open hand at start)
        assert wait_for(lambda: browser.evaluate(
            "document.getElementById('positions').children.length") == 5, 60), view.output()
        assert wait_for(lambda: driver.output() and browser.evaluate(
            "!!document.querySelector('[data-health=safe]')"), 60), driver.output()

        # a published trajectory moves the drawn fingers within 2 s; one message is sent
        # per try, so both ends must have matched: the source sees the driver's
        # subscription and the driver the source's publisher
        assert wait_for(lambda: re.search(r"subscribers \S+ [1-9]", source.output()), 60), (
            source.output())
        assert wait_for(lambda: "trajectory publisher appeared: /trajectory_source"
                        in driver.output(), 60), driver.output()
        assert max(fingers(browser).values()) < 0.2, fingers(browser)
        # up to three tries (close, open, close): a loaded machine can starve the nodes once
        timings = []
        for attempt in range(3):
            closing = attempt % 2 == 0
            moved = ((lambda f: min(f.values()) > 0.1) if closing
                     else (lambda f: max(f.values()) < 0.9))
            before = source.output().count("published")
            source.send("once 1,1,1,1,1" if closing else "once 0,0,0,0,0")
            assert wait_for(lambda m=moved: m(fingers(browser)), 60, interval_s=0.02), (
                fingers(browser), driver.output()[-2000:])
            shown = time.time()
            stamp = browser.evaluate("Number(document.body.dataset.jointStamp)")
            published = float(re.findall(r"published (\S+)", source.output())[before])
            timings.append(f"drawn {shown - published:.2f} s after the publish (joint state "
                           f"stamped {stamp - published:.2f} s after it, drawn "
                           f"{shown - stamp:.2f} s after its stamp)")
            print(f"{'closing' if closing else 'opening'}: {timings[-1]}")
            if shown - published < 2.0:
                break
            assert wait_for(lambda c=closing: (min(fingers(browser).values()) > 0.9) if c
                            else (max(fingers(browser).values()) < 0.1), 60)
        assert shown - published < 2.0, f"the drawn fingers took more than 2 s: {timings}"

        # the word appears in the list, with decision, distance and speaker score
        assert wait_for(lambda: browser.evaluate(
            "!!document.querySelector('#utterances li[data-word=three]')"), 60), view.output()
        words.send("stop")
        text = browser.evaluate("document.querySelector('#utterances li').textContent")
        assert "moved the hand" in text and "distance 0.12" in text and "speaker gate off" in text

        # a parameter set from the page reaches the node; a refused one shows the reason
        name = "/hand_driver.limits.max"
        assert wait_for(lambda: param_row(browser, name) is not None, 60), view.output()
        set_from_page(browser, name, "1, 1, 1, 1, 0.9")
        assert wait_for(lambda: (param_row(browser, name) or {}).get("message", "").startswith(
            "set to"), 30), (param_row(browser, name), view.output())
        assert param_get(tmp_path, "/hand_driver", "limits.max") == "[1.0, 1.0, 1.0, 1.0, 0.9]"
        set_from_page(browser, name, "1, 1, 1, 1, 2")
        assert wait_for(lambda: (param_row(browser, name) or {}).get("error"), 30), (
            param_row(browser, name), view.output())
        row = param_row(browser, name)
        assert "refused" in row["message"] and "[0, 1]" in row["message"], row
        assert row["value"] == "1, 1, 1, 1, 0.9", row  # the node kept its value
        assert "refused setting /hand_driver.limits.max" in view.output()

        # the page's own test gesture (clientPublish) opens the hand again
        browser.evaluate("[...document.querySelectorAll('#gesture .preset')]"
                         ".find(b => b.textContent === 'open').click()")
        assert wait_for(lambda: max(fingers(browser).values()) < 0.2, 30), (
            fingers(browser), view.output())
        source.send("once 1,0,1,1,1")  # end on a gesture worth a picture
        assert wait_for(lambda: fingers(browser)["middle"] > 0.7, 30)
        time.sleep(1.0)  # let the plot show the step
        shot = browser.screenshot(tmp_path / "view_page.png")
        assert shot.stat().st_size > 10_000
        print(f"screenshot: {shot}")
    finally:
        if browser is not None:
            browser.close()
        for p in (view, words, source, driver, sim):
            p.stop()


def lan_address() -> str | None:
    """This machine's address on its outbound interface (no packet is sent), if any."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))
        except OSError:
            return None
        address = s.getsockname()[0]
    return None if address.startswith("127.") else address


def test_from_another_host_the_page_needs_the_printed_token(tmp_path):
    address = lan_address()
    if address is None:
        pytest.skip("no non-loopback IPv4 address to serve the page on")
    driver = node_process("hand_driver", "hand_driver_node", tmp_path, "hand_driver")
    sim = node_process("hand_sim", "hand_sim_node", tmp_path, "hand_sim")
    ws_port, http_port = free_port(), free_port()
    view = ManagedProcess([sys.executable, "-m", "speech_hand_cli.cli", "view", "--host",
                           "0.0.0.0", "--port", str(ws_port), "--http-port", str(http_port)],
                          tmp_path, "view")
    browser = None
    name = "/hand_driver.limits.min"
    try:
        assert wait_for(lambda: "?token=" in view.output(), 60), view.output()
        token = re.search(r"\?token=(\S+)", view.output()).group(1)
        browser = Browser(tmp_path / "chromium")
        # without the token: the page loads and streams, but a set is refused with the reason
        browser.navigate(f"http://{address}:{http_port}/")
        assert wait_for(lambda: param_row(browser, name) is not None, 60), view.output()
        assert browser.evaluate("location.hostname") == address
        set_from_page(browser, name, "0.1, 0, 0, 0, 0")
        assert wait_for(lambda: (param_row(browser, name) or {}).get("error"), 30), (
            param_row(browser, name), view.output())
        assert "wrong or missing token" in param_row(browser, name)["message"]
        assert param_get(tmp_path, "/hand_driver", "limits.min") == "[0.0, 0.0, 0.0, 0.0, 0.0]"
        # with the link `view` printed: the same set reaches the node
        browser.navigate(f"http://{address}:{http_port}/?token={token}")
        assert wait_for(lambda: "gave the token" in view.output(), 60), view.output()
        assert wait_for(lambda: param_row(browser, name) is not None, 60)
        set_from_page(browser, name, "0.1, 0, 0, 0, 0")
        assert wait_for(lambda: (param_row(browser, name) or {}).get("message", "").startswith(
            "set to"), 30), (param_row(browser, name), view.output())
        assert param_get(tmp_path, "/hand_driver", "limits.min") == "[0.1, 0.0, 0.0, 0.0, 0.0]"
        assert "wrong or missing token" in view.output()
    finally:
        if browser is not None:
            browser.close()
        for p in (view, driver, sim):
            p.stop()


class RefusingFoxgloveServer:
    """A Foxglove WebSocket server that refuses the first subscribe as an unknown channel.

    foxglove-sdk records a channel only after it has sent the advertisement, so a page that
    subscribes at once can be told "Unknown channel ID" for a channel that exists.
    """

    GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

    def __init__(self, schema: str, joint_state_cdr: bytes) -> None:
        self.schema, self.cdr = schema, joint_state_cdr
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.subscribes: list[dict] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.serve, daemon=True)
        self.thread.start()

    def send(self, sock: socket.socket, opcode: int, payload: bytes) -> None:
        n = len(payload)  # a server's frames are not masked
        head = bytes([0x80 | opcode]) + (bytes([n]) if n < 126 else
                                         bytes([126]) + struct.pack("!H", n))
        sock.sendall(head + payload)

    def serve(self) -> None:
        sock, _ = self.listener.accept()
        request = b""
        while b"\r\n\r\n" not in request:
            request += sock.recv(4096)
        key = re.search(rb"Sec-WebSocket-Key: (\S+)", request).group(1).decode()
        accept = base64.b64encode(hashlib.sha1((key + self.GUID).encode()).digest()).decode()
        sock.sendall(("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                      f"Connection: Upgrade\r\nSec-WebSocket-Accept: {accept}\r\n"
                      "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
        text = lambda d: self.send(sock, TEXT, json.dumps(d).encode())  # noqa: E731
        text({"op": "serverInfo", "name": "refusing", "capabilities": [],
              "supportedEncodings": [], "metadata": {}, "sessionId": "1"})
        text({"op": "advertise", "channels": [{
            "id": 7, "topic": "/hand/joint_states", "encoding": "cdr",
            "schemaName": "sensor_msgs/msg/JointState", "schema": self.schema,
            "schemaEncoding": "ros2msg"}]})
        frames = WebSocket.__new__(WebSocket)  # its frame reader unmasks the page's frames
        frames.sock, frames.buffer, frames.peer = sock, b"", "the page"
        sock.settimeout(0.1)
        subscription = None
        while not self.stop.is_set():
            try:
                opcode, payload = frames.read_frame()
            except TimeoutError:
                if subscription is not None:
                    self.send(sock, BINARY, struct.pack("<BIQ", 1, subscription,
                                                        time.time_ns()) + self.cdr)
                continue
            except (ConnectionError, OSError):
                return
            message = json.loads(payload) if opcode == TEXT else {}
            if message.get("op") != "subscribe":
                continue
            self.subscribes.append(message)
            if len(self.subscribes) == 1:
                text({"op": "status", "level": 2, "message": "Unknown channel ID: 7"})
            else:
                subscription = message["subscriptions"][0]["id"]
        sock.close()

    def close(self) -> None:
        self.stop.set()
        self.listener.close()
        self.thread.join(timeout=10)


def test_a_subscription_refused_as_an_unknown_channel_is_asked_again(tmp_path):
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from speech_hand_cli.bag_io import InstalledTypes
    from speech_hand_cli.view_web import PageServer, web_root

    state = JointState(name=["thumb", "index", "middle", "ring", "pinky"],
                       position=[0.8, 0.1, 0.8, 0.8, 0.8])
    server = RefusingFoxgloveServer(InstalledTypes().msgdef("sensor_msgs/msg/JointState")[0],
                                    serialize_message(state))
    page = PageServer("127.0.0.1", 0, web_root(), {"wsPort": server.port,
                                                   "tokenRequired": False, "readOnly": False})
    page.start()
    browser = None
    try:
        browser = Browser(tmp_path / "chromium")
        browser.navigate(f"http://127.0.0.1:{page.port}/")
        assert wait_for(lambda: fingers(browser).get("middle", 0) > 0.7, 60), (
            fingers(browser), server.subscribes)
        assert len(server.subscribes) == 2, server.subscribes
        assert fingers(browser)["index"] < 0.2
        # the refusal was the server's race, not the user's business: no error shown
        assert "Unknown channel" not in browser.evaluate(
            "document.getElementById('params-note').textContent")
    finally:
        if browser is not None:
            browser.close()
        page.stop()
        server.close()
