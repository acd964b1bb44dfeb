#!/usr/bin/env node
// Independent MCAP reader: counts messages per topic with @mcap/core's indexed reader and
// prints JSON {"topics": {topic: count}, "messages": N, "metadata": [names]}.
// Usage: node count.js FILE.mcap   (run `npm ci` here first)
"use strict";
const fs = require("fs/promises");
const { McapIndexedReader } = require("@mcap/core");
const decompressLZ4 = require("@foxglove/wasm-lz4");
const zstd = require("@foxglove/wasm-zstd");

async function main(path) {
  await decompressLZ4.isLoaded;
  await zstd.isLoaded;
  const handle = await fs.open(path, "r");
  const readable = {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, size) => {
      const buffer = new Uint8Array(Number(size));
      await handle.read(buffer, 0, Number(size), Number(offset));
      return buffer;
    },
  };
  const reader = await McapIndexedReader.Initialize({
    readable,
    decompressHandlers: {
      lz4: (buffer, size) => decompressLZ4(buffer, Number(size)),
      zstd: (buffer, size) => zstd.decompress(buffer, Number(size)),
    },
  });
  const topics = {};
  let messages = 0;
  for await (const message of reader.readMessages()) {
    const topic = reader.channelsById.get(message.channelId).topic;
    topics[topic] = (topics[topic] || 0) + 1;
    messages += 1;
  }
  const metadata = [...reader.metadataIndexes.map((m) => m.name)];
  await handle.close();
  process.stdout.write(JSON.stringify({ topics, messages, metadata }) + "\n");
}

if (process.argv.length !== 3) {
  process.stderr.write("usage: node count.js FILE.mcap\n");
  process.exit(2);
}
main(process.argv[2]).catch((err) => {
  process.stderr.write(`mcap-count: ${err.stack || err}\n`);
  process.exit(1);
});
