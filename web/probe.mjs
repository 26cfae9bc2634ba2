// Measures `speech-hand view` with Foxglove's own client (@foxglove/ws-protocol on `ws`):
// for each subprotocol, does the handshake pass, which capabilities are advertised, do
// /tf and /hand/joint_states arrive and decode, does a refused parameter set say why.
//   cd web && npm ci && node probe.mjs ws://127.0.0.1:8765
// Prints one JSON object per subprotocol.
import wsProtocol from "@foxglove/ws-protocol";
import rosmsg from "@foxglove/rosmsg";
import serialization from "@foxglove/rosmsg2-serialization";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol; // CommonJS packages: named exports via the default
const { parse } = rosmsg;
const { MessageReader } = serialization;

const url = process.argv[2] ?? "ws://127.0.0.1:8765";
const waitS = Number(process.argv[3] ?? 20);

function probe(subprotocol) {
  return new Promise((resolve) => {
    const result = { subprotocol, handshake: null, capabilities: null, messages: {}, decoded: {}, refusal: null };
    const ws = new WebSocket(url, [subprotocol]);
    ws.on("unexpected-response", (_req, res) => {
      result.handshake = `HTTP ${res.statusCode}`;
      resolve(result);
    });
    const client = new FoxgloveClient({ ws });
    const readers = new Map();
    const timer = setTimeout(done, waitS * 1000);
    function done() {
      clearTimeout(timer);
      client.close();
      resolve(result);
    }
    function check() {
      const n = (t) => result.messages[t] ?? 0;
      if (n("/tf") >= 10 && n("/hand/joint_states") >= 10 && result.refusal) done();
    }
    client.on("open", () => { result.handshake = "101 Switching Protocols"; });
    client.on("error", (err) => { result.error = String(err?.message ?? err); });
    client.on("serverInfo", (info) => {
      result.capabilities = info.capabilities;
      if (info.capabilities.includes("parameters")) {
        client.setParameters([{ name: "/hand_driver.limits.max", value: [1, 1, 1, 1, 2], type: "float64_array" }], "probe");
      }
    });
    client.on("status", (s) => { if (s.id?.startsWith("param:")) { result.refusal = s.message; check(); } });
    client.on("advertise", (channels) => {
      for (const c of channels) {
        if (c.topic !== "/tf" && c.topic !== "/hand/joint_states") continue;
        readers.set(client.subscribe(c.id), { topic: c.topic, reader: new MessageReader(parse(c.schema, { ros2: true })) });
      }
    });
    client.on("message", ({ subscriptionId, data }) => {
      const r = readers.get(subscriptionId);
      if (!r) return;
      result.messages[r.topic] = (result.messages[r.topic] ?? 0) + 1;
      const msg = r.reader.readMessage(data);
      result.decoded[r.topic] = r.topic === "/tf"
        ? `${msg.transforms.length} transforms, first ${msg.transforms[0]?.header.frame_id} -> ${msg.transforms[0]?.child_frame_id}`
        : `names ${msg.name.join(",")}`;
      check();
    });
  });
}

for (const sub of [FoxgloveClient.SUPPORTED_SUBPROTOCOL ?? "foxglove.websocket.v1", "foxglove.sdk.v1"]) {
  console.log(JSON.stringify(await probe(sub)));
}
process.exit(0);
