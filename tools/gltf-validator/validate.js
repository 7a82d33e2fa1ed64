// Validates glTF/GLB files with the Khronos glTF Validator and prints one JSON report per file
// (one line each) on stdout: {"file", "errors", "warnings", "infos", "hints", "messages": [...]}.
// Usage: node validate.js FILE [FILE ...]
'use strict';
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');

async function validateOne(file) {
  const data = new Uint8Array(fs.readFileSync(file));
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues: 200,
    // Resources other than the embedded buffer are refused: we only write self-contained GLBs.
    externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri} not allowed`)),
  });
  const issues = report.issues;
  return {
    file,
    errors: issues.numErrors,
    warnings: issues.numWarnings,
    infos: issues.numInfos,
    hints: issues.numHints,
    messages: issues.messages.map((m) => ({ code: m.code, severity: m.severity, message: m.message, pointer: m.pointer })),
  };
}

(async () => {
  let failed = false;
  for (const file of process.argv.slice(2)) {
    try {
      console.log(JSON.stringify(await validateOne(file)));
    } catch (err) {
      failed = true;
      console.log(JSON.stringify({ file, errors: -1, fatal: String(err) }));
    }
  }
  process.exit(failed ? 1 : 0);
})();
