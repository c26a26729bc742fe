// node read_mcap.cjs FILE...: each MCAP file read with @mcap/core's McapIndexedReader (zstd chunks
// decompressed by fzstd) and, as a second pass, its McapStreamReader; every message decoded with
// its channel's schema. Prints one JSON line per file: header, chunk compressions, per topic the
// schema, the count, the first and last decoded messages, and the stream reader's message count.
"use strict";
const fs = require("fs/promises");
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const { decompress } = require("fzstd");
const { decoderFor, plain } = require("./decode.cjs");

const decompressHandlers = { zstd: (buf, size) => decompress(buf, new Uint8Array(Number(size))) };

async function readOne(path) {
  const fh = await fs.open(path, "r");
  try {
    const readable = {
      size: async () => BigInt((await fh.stat()).size),
      read: async (offset, size) => {
        const buf = new Uint8Array(Number(size));
        const { bytesRead } = await fh.read(buf, 0, Number(size), Number(offset));
        if (bytesRead !== Number(size)) throw new Error(`short read at ${offset}`);
        return buf;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const out = { path, profile: reader.header.profile, library: reader.header.library, chunks: reader.chunkIndexes.length,
      compression: [...new Set(reader.chunkIndexes.map((c) => c.compression))], topics: {}, messages: 0, streamMessages: 0 };
    const decoders = new Map();
    for (const [id, ch] of reader.channelsById) {
      const s = reader.schemasById.get(ch.schemaId);
      decoders.set(id, decoderFor(ch.messageEncoding, s.name, s.encoding, s.data));
      out.topics[ch.topic] = { schemaName: s.name, schemaEncoding: s.encoding, messageEncoding: ch.messageEncoding, count: 0 };
    }
    for await (const m of reader.readMessages()) {
      const ch = reader.channelsById.get(m.channelId);
      const t = out.topics[ch.topic];
      const msg = plain(decoders.get(m.channelId)(m.data));
      if (t.count === 0) t.first = msg;
      t.last = msg;
      t.count += 1;
      out.messages += 1;
    }
    const stream = new McapStreamReader({ decompressHandlers });
    stream.append(await fs.readFile(path));
    for (let rec; (rec = stream.nextRecord()); ) if (rec.type === "Message") out.streamMessages += 1;
    if (!stream.done()) throw new Error(`${path}: the stream reader did not reach the end`);
    return out;
  } finally {
    await fh.close();
  }
}

(async () => {
  for (const path of process.argv.slice(2)) process.stdout.write(JSON.stringify(await readOne(path)) + "\n");
})().catch((e) => { process.stderr.write(`read_mcap: ${e.stack || e}\n`); process.exit(1); });
