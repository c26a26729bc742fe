// Decoders of the product's message encodings, from the schema each channel carries:
// protobuf (a FileDescriptorSet, protobufjs), json (with a JSON Schema), cdr (ros2msg text).
"use strict";
const protobuf = require("protobufjs");
require("protobufjs/ext/descriptor");
const { parse: parseRosMsg } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg2-serialization");

const text = new TextDecoder();

function decoderFor(messageEncoding, schemaName, schemaEncoding, schemaData) {
  if (messageEncoding === "protobuf" && schemaEncoding === "protobuf") {
    const root = protobuf.Root.fromDescriptor(schemaData);
    const type = root.lookupType(schemaName);
    return (data) => type.toObject(type.decode(data), { longs: Number, enums: String, defaults: true });
  }
  if (messageEncoding === "json") {
    if (schemaEncoding !== "jsonschema") throw new Error(`json channel with schema encoding ${schemaEncoding}`);
    JSON.parse(text.decode(schemaData)); // the schema itself is JSON
    return (data) => JSON.parse(text.decode(data));
  }
  if (messageEncoding === "cdr" && schemaEncoding === "ros2msg") {
    const reader = new MessageReader(parseRosMsg(text.decode(schemaData), { ros2: true }));
    return (data) => reader.readMessage(data);
  }
  throw new Error(`no decoder for ${messageEncoding} / ${schemaEncoding}`);
}

// JSON of decoded values (bigint as number, typed arrays as arrays)
function plain(value) {
  return JSON.parse(JSON.stringify(value, (_k, v) => {
    if (typeof v === "bigint") return Number(v);
    if (ArrayBuffer.isView(v)) return Array.from(v);
    if (v && v.type === "Buffer" && Array.isArray(v.data)) return v.data; // a Buffer after its toJSON
    return v;
  }));
}

module.exports = { decoderFor, plain };
