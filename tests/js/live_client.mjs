// Subscribes to a running rtcore's live view as the Foxglove app does: @foxglove/ws-protocol's
// FoxgloveClient over the `ws` WebSocket, each advertised ros2msg schema parsed by
// @foxglove/rosmsg, each MessageData decoded by @foxglove/rosmsg2-serialization.
// Usage: node live_client.mjs ws://HOST:PORT TOPIC SECONDS
// Prints one JSON object: {advertised, messages, errors, first, last, log_times: [first, last]}.
import wsProtocol from "@foxglove/ws-protocol";
import { parse as parseMessageDefinition } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import { plain } from "./plain.mjs";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const [url, topic, seconds] = process.argv.slice(2);
const out = { server: null, advertised: [], messages: 0, errors: [], first: null, last: null, log_times: [] };
const readers = new Map();


function finish() {
  console.log(JSON.stringify(out));
  process.exit(0);
}

function connect() {
  const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  client.on("error", (err) => {
    if (out.messages === 0 && out.server === null) setTimeout(connect, 100);   // not up yet
    else out.errors.push(`client: ${err.message ?? err}`);
  });
  client.on("serverInfo", (info) => { out.server = info.name; });
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      out.advertised.push(ch.topic);
      if (ch.topic !== topic) continue;
      try {
        const defs = parseMessageDefinition(ch.schema, { ros2: true });
        readers.set(client.subscribe(ch.id), new MessageReader(defs));
      } catch (err) {
        out.errors.push(`schema: ${err.message}`);
      }
    }
  });
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    const reader = readers.get(subscriptionId);
    if (!reader) return;
    try {
      const m = reader.readMessage(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
      out.messages += 1;
      if (out.first === null) { out.first = plain(m); out.log_times[0] = Number(timestamp); }
      out.last = plain(m);
      out.log_times[1] = Number(timestamp);
    } catch (err) {
      if (out.errors.length < 20) out.errors.push(`message: ${err.message}`);
    }
  });
}

connect();
setTimeout(finish, Number(seconds) * 1000);
