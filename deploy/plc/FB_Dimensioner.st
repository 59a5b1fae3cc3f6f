(* FB_Dimensioner: reads the dimensioning station's result block and hands each bag's result to
   the PLC program once.  IEC 61131-3 Structured Text (Codesys 3.5; TIA Portal SCL takes it with the
   changes in README.md).  Register map version 2 (docs/register-map.md).

   The PLC program owns the Modbus client (Codesys ModbusTCP Client channel, TIA MB_CLIENT):
   every scan it reads holding registers 0..39 of the station into aResult, sets xReadDone in the
   scan the read completes (xReadError if it failed), and writes uiAckSequence to holding register
   101 in each scan xWriteAck is TRUE.

   Rules it follows (the station's handshake):
   - A result is valid while status bit 2 is set; its key is the sequence (register 5).
   - A sequence equal to the last one taken is a repeat (the ack has not landed yet, or the
     station published it again after a restart): it is acknowledged again, never a new bag.
   - The station's heartbeat (register 0) must change within tHeartbeatTimeout; a failed read
     does not change it, so a lost link ends in xHeartbeatFault too. *)
FUNCTION_BLOCK FB_Dimensioner
VAR_INPUT
    aResult : ARRAY[0..39] OF WORD;        (* holding 0..39, as last read *)
    xReadDone : BOOL;                      (* TRUE in the scan a read of aResult completed *)
    xReadError : BOOL;                     (* TRUE in the scan a read failed *)
    xWordSwap : BOOL := FALSE;             (* FALSE: ABCD (station default), TRUE: CDAB *)
    tHeartbeatTimeout : TIME := T#3S;      (* the station counts once a second *)
END_VAR
VAR_OUTPUT
    xNewResult : BOOL;                     (* TRUE for one scan when a new bag's result was taken *)
    uiSequence : UINT;                     (* sequence of the result taken *)
    uiStatus : UINT;                       (* 1 OK, 2 rejected, 3 failed *)
    uiReason : UINT;                       (* reason code when not OK *)
    rLength_mm : REAL;
    rWidth_mm : REAL;
    rHeight_mm : REAL;
    udiTrackingId : UDINT;                 (* the ID the PLC wrote with the trigger, 0 = none *)
    udiResultTime : UDINT;                 (* Unix seconds when the result became final *)
    xClockUnsynced : BOOL;                 (* the station's clock was not synced at udiResultTime *)
    xWriteAck : BOOL;                      (* write uiAckSequence to holding 101 this scan *)
    uiAckSequence : UINT;
    uiRepeats : UINT;                      (* reads that showed a sequence already taken *)
    xHeartbeatFault : BOOL;                (* the station's heartbeat stopped: treat results as lost *)
    uiState : UINT;                        (* PackML state (register 1) *)
    uiFaultCode : UINT;                    (* fault code (register 4) *)
END_VAR
VAR
    uiLastSequence : UINT;                 (* 0: none taken yet (the station never shows 0) *)
    uiLastHeartbeat : UINT;
    xHeartbeatSeen : BOOL;
    tonHeartbeat : TON;
    wHigh : WORD;
    wLow : WORD;
END_VAR

xNewResult := FALSE;
xWriteAck := FALSE;

IF xReadDone AND NOT xReadError THEN
    uiState := WORD_TO_UINT(aResult[1]);
    uiFaultCode := WORD_TO_UINT(aResult[4]);
    IF NOT xHeartbeatSeen OR WORD_TO_UINT(aResult[0]) <> uiLastHeartbeat THEN
        uiLastHeartbeat := WORD_TO_UINT(aResult[0]);
        xHeartbeatSeen := TRUE;
        tonHeartbeat(IN := FALSE, PT := tHeartbeatTimeout);  (* restart the timeout *)
    END_IF;
    IF (aResult[3] AND 16#0004) <> 0 THEN  (* status bit 2: result valid *)
        IF WORD_TO_UINT(aResult[5]) = uiLastSequence THEN
            uiRepeats := uiRepeats + 1;
        ELSE
            uiSequence := WORD_TO_UINT(aResult[5]);
            uiStatus := WORD_TO_UINT(aResult[6]);
            uiReason := WORD_TO_UINT(aResult[7]);
            rLength_mm := UINT_TO_REAL(WORD_TO_UINT(aResult[8])) / 10.0;
            rWidth_mm := UINT_TO_REAL(WORD_TO_UINT(aResult[9])) / 10.0;
            rHeight_mm := UINT_TO_REAL(WORD_TO_UINT(aResult[10])) / 10.0;
            IF xWordSwap THEN
                wHigh := aResult[28];
                wLow := aResult[27];
            ELSE
                wHigh := aResult[27];
                wLow := aResult[28];
            END_IF;
            udiTrackingId := SHL(WORD_TO_UDINT(wHigh), 16) OR WORD_TO_UDINT(wLow);
            IF xWordSwap THEN
                wHigh := aResult[30];
                wLow := aResult[29];
            ELSE
                wHigh := aResult[29];
                wLow := aResult[30];
            END_IF;
            udiResultTime := SHL(WORD_TO_UDINT(wHigh), 16) OR WORD_TO_UDINT(wLow);
            xClockUnsynced := (aResult[31] AND 16#0003) <> 0;  (* unsynced, or not known *)
            uiLastSequence := uiSequence;
            xNewResult := TRUE;
        END_IF;
        uiAckSequence := WORD_TO_UINT(aResult[5]);
        xWriteAck := TRUE;
    END_IF;
END_IF;

tonHeartbeat(IN := TRUE, PT := tHeartbeatTimeout);
xHeartbeatFault := tonHeartbeat.Q;

END_FUNCTION_BLOCK
