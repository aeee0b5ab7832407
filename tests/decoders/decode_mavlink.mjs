#!/usr/bin/env node
// Independent MAVLink decoder for the vispos tests: node-mavlink, not pymavlink,
// so an encoding bug in pymavlink (or in how we drive it) cannot hide itself.
//
// Usage: node decode_mavlink.mjs FILE [KEY_HEX]
//
// FILE holds concatenated raw MAVLink packets (no tlog timestamps). Prints one
// JSON object per line on stdout:
//   {"name": "VISION_POSITION_ESTIMATE", "protocol": "v2",
//    "header": {"seq", "sysid", "compid", "msgid", "payload_length",
//               "incompat_flags", "compat_flags"},
//    "fields": {<MAVLink XML field name>: value, ...}}
// uint64 fields are printed as exact JSON integers; float fields as the exact
// float32 value (shortest double repr); arrays as lists.
// "signature" is null for unsigned packets, else {"link_id", "timestamp",
// "valid"}: valid is node-mavlink's own check against KEY_HEX (32-byte key as
// 64 hex digits; null when no key is given).
// Problems are lines {"error": KIND, "detail": ...} with KIND one of
// bad_crc, unknown_msgid, unaccounted_bytes, truncated, bad_signature (only
// with KEY_HEX); any error -> exit 1.
// Exit 2: usage or I/O error.

import { readFileSync } from 'node:fs'
import {
  MavLinkPacketSplitter, MavLinkPacketParser, MavLinkProtocolV2,
  minimal, common, ardupilotmega,
} from 'node-mavlink'

const REGISTRY = { ...minimal.REGISTRY, ...common.REGISTRY, ...ardupilotmega.REGISTRY }

function toJson(obj) {
  // JSON.stringify cannot do BigInt; emit the digits unquoted so Python's json
  // reads an exact int.
  const marked = JSON.stringify(obj, (_k, v) => (typeof v === 'bigint' ? `__bigint__${v}` : v))
  return marked.replace(/"__bigint__(-?\d+)"/g, '$1')
}

function hex(buf) {
  return Buffer.from(buf).toString('hex')
}

function main() {
  if (process.argv.length !== 3 && process.argv.length !== 4) {
    process.stderr.write('usage: decode_mavlink.mjs FILE [KEY_HEX]\n')
    process.exit(2)
  }
  const key = process.argv.length === 4 ? Buffer.from(process.argv[3], 'hex') : null
  if (key !== null && key.length !== 32) {
    process.stderr.write('KEY_HEX must be 64 hex digits\n')
    process.exit(2)
  }
  let data
  try {
    data = readFileSync(process.argv[2])
  } catch (err) {
    process.stderr.write(`cannot read ${process.argv[2]}: ${err.message}\n`)
    process.exit(2)
  }

  const lines = []
  let errors = 0
  let bytesInValidPackets = 0
  const error = (kind, detail) => {
    errors++
    lines.push(toJson({ error: kind, detail }))
  }

  const splitter = new MavLinkPacketSplitter({}, {
    onCrcError: (buffer) => error('bad_crc', { packet_hex: hex(buffer) }),
  })
  const parser = new MavLinkPacketParser()
  splitter.pipe(parser)

  parser.on('data', (packet) => {
    bytesInValidPackets += packet.buffer.length
    const h = packet.header
    const clazz = REGISTRY[h.msgid]
    if (!clazz) {
      // The splitter only lets through msgids with a known CRC_EXTRA, so this
      // means the registries above and the magic-number table disagree.
      error('unknown_msgid', { msgid: h.msgid, seq: h.seq })
      return
    }
    const decoded = packet.protocol.data(packet.payload, clazz)
    const fields = {}
    for (const f of clazz.FIELDS) fields[f.source] = decoded[f.name]
    let signature = null
    if (packet.signature) {
      const s = packet.signature
      signature = { link_id: s.linkId, timestamp: s.timestamp, valid: key ? s.matches(key) : null }
      if (key && !signature.valid) error('bad_signature', { msgid: h.msgid, seq: h.seq })
    }
    lines.push(toJson({
      name: clazz.MSG_NAME,
      protocol: packet.protocol instanceof MavLinkProtocolV2 ? 'v2' : 'v1',
      header: {
        seq: h.seq,
        sysid: h.sysid,
        compid: h.compid,
        msgid: h.msgid,
        payload_length: h.payloadLength,
        incompat_flags: h.incompatibilityFlags ?? null,
        compat_flags: h.compatibilityFlags ?? null,
      },
      signature,
      fields,
    }))
  })

  parser.on('finish', () => {
    if (splitter.unknownPackagesCount > 0) {
      error('unknown_msgid', { count: splitter.unknownPackagesCount })
    }
    if (splitter.buffer.length > 0) {
      error('truncated', { leftover_hex: hex(splitter.buffer) })
    }
    // Anything not inside a CRC-valid packet (garbage, resync after a bad CRC)
    // is reported, never skipped silently.
    if (bytesInValidPackets !== data.length) {
      error('unaccounted_bytes', { file_bytes: data.length, valid_packet_bytes: bytesInValidPackets })
    }
    process.stdout.write(lines.map((l) => l + '\n').join(''))
    process.exitCode = errors > 0 ? 1 : 0
  })

  splitter.end(data)
}

main()
