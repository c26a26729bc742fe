// node view_client.cjs URL TIMEOUT_S: @foxglove/ws-protocol's FoxgloveClient (over `ws`, offering
// its own subprotocol, foxglove.websocket.v1) subscribes to every scene topic and to the powered
// cells' setpoints, decodes what arrives, and prints one JSON line "subscribed" once subscribed,
// then one JSON line of what it saw when the scene is complete (exit 0) or at the timeout (exit 1).
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const { decoderFor, plain } = require("./decode.cjs");

const [url, timeoutS] = process.argv.slice(2);
const SCENE = ["/scene/corridor", "/scene/vehicle", "/scene/desired", "/tf", "/log"];
const seen = { subprotocol: null, serverInfo: null, advertised: {}, counts: {}, last: {}, logs: [], errors: [] };
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const subs = new Map();
let announced = false;

function complete() {
  return ["/scene/corridor", "/scene/vehicle", "/scene/desired", "/tf"].every((t) => seen.counts[t] > 0)
    && seen.logs.some((m) => m.startsWith("armed plan")) && seen.counts["atugv/setpoint/cell/1"] > 0;
}

function finish(code) {
  process.stdout.write(JSON.stringify(seen) + "\n", () => process.exit(code));
}

const timer = setTimeout(() => finish(1), Number(timeoutS) * 1000);
client.on("open", () => { seen.subprotocol = ws.protocol; });
client.on("error", (e) => { seen.errors.push(String(e && e.message ? e.message : e)); });
client.on("close", () => { clearTimeout(timer); finish(1); });
client.on("serverInfo", (info) => { seen.serverInfo = info; });
client.on("advertise", (channels) => {
  for (const ch of channels) {
    seen.advertised[ch.topic] = { encoding: ch.encoding, schemaName: ch.schemaName, schemaEncoding: ch.schemaEncoding };
    if (!SCENE.includes(ch.topic) && ch.topic !== "atugv/setpoint/cell/1") continue;
    // the advertised schema: base64 for binary schema encodings (protobuf), text otherwise
    const data = ch.schemaEncoding === "protobuf" ? Buffer.from(ch.schema, "base64") : Buffer.from(ch.schema, "utf8");
    const decode = decoderFor(ch.encoding, ch.schemaName, ch.schemaEncoding, data);
    subs.set(client.subscribe(ch.id), { topic: ch.topic, decode });
  }
  if (!announced && SCENE.every((t) => [...subs.values()].some((s) => s.topic === t))) {
    announced = true;
    process.stdout.write(JSON.stringify({ subscribed: [...subs.values()].map((s) => s.topic) }) + "\n");
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const sub = subs.get(subscriptionId);
  if (!sub) return;
  let msg;
  try {
    msg = sub.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  } catch (e) {
    seen.errors.push(`${sub.topic}: ${e.message}`);
    return;
  }
  seen.counts[sub.topic] = (seen.counts[sub.topic] || 0) + 1;
  seen.last[sub.topic] = plain(msg);
  if (sub.topic === "/log") seen.logs.push(msg.message);
  if (complete()) { clearTimeout(timer); ws.close(); finish(0); }
});
