// An independent Foxglove WebSocket client for the live view's test: @foxglove/ws-protocol's
// FoxgloveClient (npm) over `ws`, decoding each channel by the schema the server advertises —
// protobuf channels with protobufjs from the advertised FileDescriptorSet (what the Foxglove app
// does), JSON channels with JSON.parse. Nothing here is incise's code.
//
// The SDK server (foxglove 0.30) negotiates the subprotocol "foxglove.sdk.v1", the current name
// of the protocol this client implements (FoxgloveClient.js: "a subprotocol which is compatible
// with the ws-protocol spec (e.g. foxglove.websocket.v1)"), so the socket offers both.
//
// usage: node foxglove_client.mjs ws://127.0.0.1:PORT SECONDS OUT.json
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import { writeFileSync } from "node:fs";

const { FoxgloveClient } = wsProtocol;
const [url, seconds, out] = process.argv.slice(2);
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const decoders = new Map(); // subscription id -> {topic, decode}
const result = { url, server: null, channels: [], surfaces: [], transforms: [], forces: [], fem: [], logs: [], tools: [], contacts: 0, errors: [] };

client.on("serverInfo", (info) => (result.server = { name: info.name, capabilities: info.capabilities }));
client.on("error", (e) => result.errors.push(String(e)));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    result.channels.push({ topic: ch.topic, encoding: ch.encoding, schemaName: ch.schemaName, schemaEncoding: ch.schemaEncoding });
    let decode;
    if (ch.encoding === "protobuf") {
      const set = descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, "base64"));
      const type = protobuf.Root.fromDescriptor(set).lookupType(ch.schemaName);
      decode = (data) => type.toObject(type.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength)), { longs: Number, defaults: true });
    } else if (ch.encoding === "json") {
      decode = (data) => JSON.parse(new TextDecoder().decode(data));
    } else {
      result.errors.push(`unknown encoding ${ch.encoding} on ${ch.topic}`);
      continue;
    }
    const id = client.subscribe(ch.id);
    decoders.set(id, { topic: ch.topic, decode });
  }
});

// foxglove schemas stamp with google.protobuf.Timestamp (seconds, nanos)
const stampNs = (t) => (t ? Number(t.seconds) * 1e9 + t.nanos : null);
client.on("message", ({ subscriptionId, data }) => {
  const d = decoders.get(subscriptionId);
  if (!d) return;
  let m;
  try { m = d.decode(data); } catch (e) { result.errors.push(`${d.topic}: ${e}`); return; }
  switch (d.topic) {
    case "/incise/surface":
      for (const e of m.entities) {
        const meta = Object.fromEntries(e.metadata.map((kv) => [kv.key, kv.value]));
        const lists = e.triangles.map((t) => ({ points: t.points.length, triangles: t.indices.length / 3, color: t.color, max_index: t.indices.reduce((a, b) => Math.max(a, b), 0) }));
        result.surfaces.push({ id: e.id, frame: e.frame_id ?? e.frameId, seq: Number(meta.seq), meta_triangles: Number(meta.triangles), triangles: lists.reduce((s, l) => s + l.triangles, 0), lists, stamp_ns: stampNs(e.timestamp) });
      }
      break;
    case "/tf":
      for (const t of m.transforms)
        if (result.transforms.length < 2000)
          result.transforms.push({ parent: t.parent_frame_id ?? t.parentFrameId, child: t.child_frame_id ?? t.childFrameId, translation: t.translation, rotation: t.rotation, stamp_ns: stampNs(t.timestamp) });
      break;
    case "/incise/tools":
      for (const e of m.entities) result.tools.push({ id: e.id, frame: e.frame_id ?? e.frameId, spheres: e.spheres.length, cylinders: e.cylinders.length, cubes: e.cubes.length });
      break;
    case "/incise/contacts": result.contacts++; break;
    case "/incise/force": if (result.forces.length < 5000) result.forces.push(m); break;
    case "/incise/fem": result.fem.push(m); break;
    case "/incise/log": result.logs.push({ level: m.level, message: m.message }); break;
  }
});

setTimeout(() => {
  writeFileSync(out, JSON.stringify(result));
  ws.close();
  process.exit(0);
}, Number(seconds) * 1000);
