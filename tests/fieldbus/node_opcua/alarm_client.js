// A node-opcua client for tests/fieldbus/test_opcua_node_client.py: subscribe to the station's
// alarms, acknowledge the first active one, read the status history.  One JSON object per line.
// Usage: node alarm_client.js URL MODEL_URI   (node-opcua-client on NODE_PATH)
"use strict";
const {
  OPCUAClient, AttributeIds, TimestampsToReturn, constructEventFilter, ClientMonitoredItem,
  DataType, UserTokenType, MessageSecurityMode, SecurityPolicy,
} = require("node-opcua-client");

// Prefixed: node-opcua writes its own notices to stdout too.
const say = (obj) => process.stdout.write("@@" + JSON.stringify(obj) + "\n");

(async () => {
  const [url, modelUri] = process.argv.slice(2);
  const client = OPCUAClient.create({
    endpointMustExist: false,
    securityMode: MessageSecurityMode.None,
    securityPolicy: SecurityPolicy.None,
    connectionStrategy: { maxRetry: 0 },
  });
  await client.connect(url);
  const session = await client.createSession({ type: UserTokenType.UserName, userName: "op", password: "op-pw" });
  const ns = (await session.readNamespaceArray()).indexOf(modelUri);
  const sub = await session.createSubscription2({
    requestedPublishingInterval: 50, publishingEnabled: true,
    requestedMaxKeepAliveCount: 10, requestedLifetimeCount: 100, maxNotificationsPerPublish: 100, priority: 1,
  });
  const fields = ["EventId", "ConditionName", "Severity", "ActiveState.Id", "AckedState.Id", "Retain", "Message"];
  const item = ClientMonitoredItem.create(
    sub,
    { nodeId: `ns=${ns};s=Dimensioner`, attributeId: AttributeIds.EventNotifier },
    { samplingInterval: 0, filter: constructEventFilter(fields), queueSize: 100, discardOldest: true },
    TimestampsToReturn.Neither,
  );
  let acked = false;
  const done = new Promise((resolve) => {
    item.on("changed", async (values) => {
      const ev = Object.fromEntries(fields.map((f, i) => [f, values[i].value]));
      const shown = { ...ev, EventId: undefined, Message: ev.Message && ev.Message.text };
      say({ event: shown });
      if (ev["ActiveState.Id"] === true && ev["AckedState.Id"] === false && !acked) {
        acked = true;
        const result = await session.call({
          objectId: `ns=1;s=Alarms.${ev.ConditionName}`,
          methodId: "ns=0;i=9111",
          inputArguments: [
            { dataType: DataType.ByteString, value: ev.EventId },
            { dataType: DataType.LocalizedText, value: { text: "seen by node-opcua" } },
          ],
        });
        say({ ack: result.statusCode.name });
      } else if (ev["AckedState.Id"] === true) {
        resolve();
      }
    });
  });
  item.on("initialized", () => say({ ready: true }));
  item.on("err", (message) => { say({ error: `monitored item: ${message}` }); process.exit(1); });
  await done;
  const end = new Date(Date.now() + 3600e3), start = new Date(Date.now() - 3600e3);
  const hist = await session.readHistoryValue({ nodeId: `ns=${ns};s=Measurement.Status` }, start, end);
  say({ history: hist.statusCode.name, values: (hist.historyData.dataValues || []).map((dv) => dv.value.value) });
  await sub.terminate();
  await session.close();
  await client.disconnect();
})().catch((err) => { say({ error: String(err && err.message || err) }); process.exit(1); });
